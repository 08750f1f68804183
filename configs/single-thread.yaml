# One thread for COLMAP, ffmpeg, ONNX Runtime and OpenMP: reruns of the same scan give
# the same SfM model (multi-threaded matching and bundle adjustment sum in another order).
runtime:
  threads: 1
