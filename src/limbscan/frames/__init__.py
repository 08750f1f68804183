"""Stage A frames' library: sharp, well-spread, upright frames from a video or a set of stills.

Video (:mod:`~limbscan.frames.video` decodes, :mod:`~limbscan.frames.select` scores and
chooses): a first decode streams small grey frames through ffmpeg's rawvideo pipe and
scores each one (variance of the Laplacian); nothing is written while scoring. A
frame survives when it is locally sharp: at least the ``window_quantile`` of the
sharpness within a moving window of ``window_s`` seconds, and at least
``window_min_ratio`` of the window's sharpest frame. The video is then cut into
``target_frames`` equal slots and the sharpest surviving frame of each slot is kept
(picks closer than ``min_spacing`` of a slot give way to the sharper one). A
second decode writes only the kept frames, full size (or ``max_side``), and, with
``marker_frames``, up to that many of the other locally sharp frames in grey for the
marker stage (evenly spread over the rest).

Stills (:mod:`~limbscan.frames.stills`): each photo is scored the same way; photos
below ``still_blur_ratio`` of the median sharpness are rejected with a warning that
lists them. OpenCV applies the EXIF orientation, ffmpeg the video's rotation metadata,
so frames are upright.

:mod:`~limbscan.frames.camera` gives the written frames' size and intrinsics,
:mod:`~limbscan.frames.plot` the sharpness plot.
"""
