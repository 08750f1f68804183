# Full-frame camera stills (the paper's Sony Alpha 7 II modality): high resolution,
# densified with a controlled downscale.
frames:
  max_side: 3000
  min_frames: 15
sfm:
  max_image_size: 2400
  max_num_features: 12000
  matcher: exhaustive
dense:
  max_image_size: 1400
  num_views: 48
  voxel_mm: 0.8
  openmvs_resolution_level: 2
