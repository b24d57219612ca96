# Parameters of triangulation_node, with their defaults.
#   ros2 run tri_node triangulation_node --ros-args --params-file config/params.yaml
# Every value here but cameras can also be changed at run time (ros2 param set
# /triangulation_node ...); invalid values are rejected with a reason. See docs/node.md for the full description.
#
# The key /**/triangulation_node matches a node of that name in any namespace (/stereo/... with
# `-r __ns:=/stereo` or the launch file's namespace:=stereo, and the root namespace), and no
# other node: feature_matcher_node also has a queue_size parameter (images, default 5), which a
# /** key would set as well wherever the two share this file (one launch, one container). A node
# renamed with `-r __node:=NAME` needs a copy keyed /**/NAME (or /** for every node).
/**/triangulation_node:
  ros__parameters:
    # Camera names, read at start-up only: camera k publishes <name>/camera_info and its
    # pixels are the matches' u<k>, v<k>. Three or more, e.g. [cam0, cam1, cam2], triangulate
    # each point from every camera that saw it (NaN pixels where one did not).
    cameras: [left, right]
    # Triangulation method. Two cameras: polynomial (Hartley & Sturm's optimal, default),
    # poly_abs, linear_eigen, linear_ls, iterative_eigen, iterative_ls, midpoint or lindstrom.
    # Three or more: optimal (the least squared reprojection error, the default for such a
    # rig: write optimal here) or linear_eigen.
    method: polynomial
    # Pairing of matches with camera_info: exact (same stamp), approximate (nearest stamp
    # within sync_slop seconds) or latest (most recent camera_info, for a static rig).
    camera_sync: exact
    sync_slop: 0.01
    # camera_info messages kept per camera, and matches kept waiting for their camera_info.
    queue_size: 10
    # Output frame; empty = the frame_id of the first camera's camera_info.
    frame_id: ""
    # Points above this RMS reprojection error (pixels) are invalid; 0.0 = no limit.
    max_reprojection_error: 0.0
    # Points whose rays meet at a smaller angle (degrees) are invalid; 0.0 = no limit.
    min_parallax_deg: 0.0
    # true: publish invalid points as NaN (one point per match); false: drop them.
    keep_invalid: true
    # Camera matrices (12 numbers, row-major 3x4, pixels) used instead of camera_info, e.g.
    #   left_p: [700.0, 0.0, 320.0, 0.0, 0.0, 700.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    # Empty = use left/camera_info and right/camera_info.
    left_p: []
    right_p: []
    # Matches are raw distorted pixels: undistort them with each camera_info's K, D, R, P.
    undistort: false
    # Add the covariance fields cov_xx ... cov_zz, for pixel_sigma pixels of noise per axis.
    publish_covariance: false
    pixel_sigma: 1.0
    # Frames with more matches are dropped with a warning; 0 = unlimited.
    max_points: 0
    # /diagnostics (diagnostic_msgs/DiagnosticArray), read-only at run time: publishing period
    # and the window over which drops are counted (seconds); WARN / ERROR levels from the share
    # of matches dropped in the window and from the time without input (seconds).
    diagnostics:
      period_sec: 1.0
      window_sec: 10.0
      drop_warn_fraction: 0.1
      drop_error_fraction: 0.5
      no_input_warn_sec: 5.0
      no_input_error_sec: 30.0
