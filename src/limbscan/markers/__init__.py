"""Stage C library: the ArUco marker map that gives a scan its millimetres.

ArUco marker maps: detection, per-tag and multi-tag PnP, incremental map building,
joint optimisation of all tag and camera poses, and the marker frame.

The workflow follows the idea of pytagmapper: every tag is a rigid square of known
side with its own 6-DoF pose, every image a camera with its own 6-DoF pose, and all
of them are optimised together by minimising the reprojection error of the tag
corners (``scipy.optimize.least_squares`` with a sparse Jacobian and a robust loss).

Conventions
-----------
* A tag's own frame has its centre at the origin, x to the right, y up and z out of
  the printed face (toward the camera); its corners in ArUco order (TL, TR, BR, BL)
  are ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)``.
* Poses are 4x4 matrices. ``tags[i]`` maps tag ``i``'s frame to the map frame;
  ``cameras[name]`` maps the map frame to the camera (x_cam = R X + t, OpenCV).
* Corner observations are undistorted pixel coordinates of a pinhole camera ``K``
  (OpenCV convention: pixel centres at integers).

Modules
-------
* :mod:`~limbscan.markers.dictionary`: the predefined dictionaries, a tag's corners.
* :mod:`~limbscan.markers.detect`: detection with sanity checks (``MarkerDetector``).
* :mod:`~limbscan.markers.refine`: sub-pixel corners from the outer edges, the outline dilation.
* :mod:`~limbscan.markers.geometry`: poses, projection, single-tag PnP, triangulation.
* :mod:`~limbscan.markers.map`: the map, its incremental building and the marker frame.
* :mod:`~limbscan.markers.optimise`: joint optimisation and the whole cleaned solve.
* :mod:`~limbscan.markers.frames`: detection over a scan's frames.
* :mod:`~limbscan.markers.solve`: the scan's map from its detections, under the stage's settings.
* :mod:`~limbscan.markers.report`: the stage's JSON outputs, report and warnings.
* :mod:`~limbscan.markers.plot`: the top view of the map.
"""
