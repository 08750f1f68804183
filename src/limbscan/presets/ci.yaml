# CI smoke test on a small synthetic scan (960x540, a few hundred frames at most).
frames:
  target_frames: 40
  min_frames: 12
  score_width: 320
  marker_frames: 200       # every locally sharp frame sharpens the map (960x540: TF corner RMS 0.12 -> 0.06 mm)
  window_s: 0.3            # the ci camera turns ~150 deg/s: a 1 s window spans half a ring
                           # and its median threshold dropped runs of sharp frames (60-100 deg gaps)
markers:                   # 20-28 px markers: centroid edges + per-tag dilation, measured (level:
  dilation_edge: centroid  # tt-conical VErel -0.16 -> -0.44 %); at 60-100 px (real-like renders) level
  dilation_per_tag: true   # is 0.05-0.1 % better in scale, so video/photo use level
sfm:
  max_image_size: 960
  max_num_features: 4096
  matcher: exhaustive      # ~40 frames: exhaustive registers every frame here, poses does not
  blank_background_px: 16  # SIFT reads grey background and CLAHE-lifted skin: the incremental
  sift_clahe: 2.0          # mapper succeeds first time (SfM 43 s, not 180-250 s), tt-cylindrical's
                           # dark skin gets limb points (2 -> 713)
  refine_keypoints: true   # tracks re-measured by patch alignment: limb points 0.16-0.26 -> 0.10-0.17 mm
dense:
  max_image_size: 960
  num_views: 40            # every kept frame gets depth maps
  pairs_per_view: 4
  pair_angle_max_deg: 45   # ~12 frames a ring: 30 deg left the back of tf-ischial without a pair
  voxel_mm: 1.0
