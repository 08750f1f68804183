# Smartphone stills (the paper's "Pixel photo" modality): ~60 shots, 4000x3000-class.
frames:
  max_side: 2000
  min_frames: 15
sfm:
  max_image_size: 2000
  matcher: exhaustive
dense:
  max_image_size: 1200
  num_views: 40
  voxel_mm: 1.0
