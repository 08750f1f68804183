"""Small, fast test scenes with exact ground truth, for the tests and the bench scripts
(lighter than :func:`limbscan.synth.synthesize`, which renders the phantoms' meshes).

* :mod:`~limbscan.synth.scenes.drawn`: a marker board, a cone-like body and a distractor
  drawn with OpenCV, exact object masks, motion blur and video encoding (stages A and B);
* :mod:`~limbscan.synth.scenes.raycast`: a textured limb on a base ray-cast with trimesh,
  written as finished ``01_frames``/``02_masks``/``03_markers`` folders (stage D);
* :mod:`~limbscan.synth.scenes.dome`: an analytic textured half-ellipsoid seen from rings of
  cameras, as dense-stage views (stage E).

Cameras are placed with :func:`limbscan.synth.cameras.look_at`.
"""
