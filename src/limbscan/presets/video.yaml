# Smartphone video (the paper's "Pixel video" modality): 1080p, ~2 minutes, handheld.
frames:
  target_frames: 150
  window_s: 1.0
sfm:
  max_image_size: 1600
  matcher: poses
  mapper: marker-poses     # triangulate from the marker-map poses, no incremental mapping
                           # (tt-conical video: mapping 53 -> 5.5 s, centres 0.043 -> 0.045 mm)
  blank_background_px: 16  # SIFT reads the frames with the background grey: extraction ~2x faster,
                           # the same keypoints inside the mask (1080p frames, 8192 features)
  sift_first_octave: 0     # no 2x upsampling: extraction 3x faster on 1080p frames, same
                           # camera accuracy (bench: 86-frame 1080p clip, 111 s -> 37 s)
dense:
  max_image_size: 960
  num_views: 40
  carve_votes: 3           # 60 carve views: segmentation 5-14 px too tight at a grazing edge in
                           # 3 of them carved a 2.6 mm dent into tf-ischial (votes 2: Hausdorff
                           # 2.57 mm; 3: 0.31 mm; tt-conical RMSE 0.090 -> 0.103 mm)
  voxel_mm: 1.0
