"""Stage D library: structure-from-motion with pycolmap, aligned to the marker frame.

The building blocks of stage D (``limbscan.stages.sfm``), each a short function
over pycolmap's options objects:

* :func:`limbscan.sfm.images.prepare_images` – the PINHOLE images (and masks) COLMAP
  sees: links to the frames, or cv2-undistorted copies when ``camera.yaml`` has distortion;
* :func:`limbscan.sfm.images.sift_images` – the copies SIFT reads: background (beyond a
  margin around the mask) set to grey, optionally CLAHE for dark skin;
* :func:`limbscan.sfm.features.extract_features` – SIFT with the foreground masks, one
  shared camera whose intrinsics stay fixed;
* :func:`limbscan.sfm.matching.match_features` – exhaustive, pose-based pairs (from the
  marker-map cameras: nearby centres looking the same way) or sequential (no loop
  detection, which would download a vocabulary tree);
* :func:`limbscan.sfm.mapping.map_incremental`, :func:`~limbscan.sfm.mapping.best_initial_pair`,
  :func:`~limbscan.sfm.mapping.map_from_poses` – the mapping strategies tried in turn;
* :func:`limbscan.sfm.align.align_to_markers` – a RANSAC Sim3 from the SfM frame to the
  marker frame over the camera centres, applied with ``Reconstruction.transform``.
* :func:`limbscan.sfm.adjust.adjust_with_markers` – bundle adjustment of the aligned model
  together with the marker corners (constant points, inverse-variance weighted against
  the features); :func:`~limbscan.sfm.adjust.anchor_to_marker_poses` – the alternative
  that holds frames at their marker poses;
* :mod:`limbscan.sfm.keypoints` – multi-view keypoint refinement of the model's tracks;
* :mod:`limbscan.sfm.reconstruct` – the stage's orchestration: the mapping strategies in
  turn, the refinements, ``report.json``;
* :mod:`limbscan.sfm.camera` (intrinsics, pixel conventions), :mod:`limbscan.sfm.toollog`
  (COLMAP's log file), :mod:`limbscan.sfm.model` (statistics, the written model, its plot).

Pixel conventions: limbscan's intrinsics are OpenCV's (pixel centres at integer
coordinates); COLMAP puts the image corner at (0, 0), so its principal point is
the OpenCV one plus 0.5 px. The written model is a normal COLMAP model.
"""
