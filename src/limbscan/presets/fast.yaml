# Quick look: fewer frames, smaller images, coarser fusion.
frames:
  target_frames: 60
  min_frames: 15
sfm:
  max_image_size: 1000
  max_num_features: 4096
  matcher: poses
  pose_neighbours: 12
dense:
  max_image_size: 640
  num_views: 24
  voxel_mm: 1.5
