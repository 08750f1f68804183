# CI smoke test on a small synthetic scan (960x540, a few hundred frames at most).
frames:
  target_frames: 40
  min_frames: 12
  score_width: 320
sfm:
  max_image_size: 960
  max_num_features: 4096
  matcher: exhaustive      # ~40 frames: exhaustive registers every frame here, poses does not
dense:
  max_image_size: 960
  num_views: 24
  voxel_mm: 1.0
