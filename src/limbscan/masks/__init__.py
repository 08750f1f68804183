"""Stage B's library: foreground masks of the limb and its marker base.

* :mod:`~limbscan.masks.onnx`: the salient-object ONNX models and where their weights
  are found (``$LIMBSCAN_MODELS``, default ``<repo>/models``).
* :mod:`~limbscan.masks.prior`: the marker prior of a frame (base outline, the prism
  that bounds the object, tighter bounds, a seed column), from the frame's markers or
  from stage C's map.
* :mod:`~limbscan.masks.grabcut`: the per-frame segmentation (model or GrabCut inside
  the prior's bounds, the component(s) standing on the base, holes filled).
* :mod:`~limbscan.masks.hull`: the masks cut to their common visual hull.
* :mod:`~limbscan.masks.quality`: IoU, outlier flags, the report and the contact sheet.
* :mod:`~limbscan.masks.export`: the masks under COLMAP's and OpenMVS's names.
"""
