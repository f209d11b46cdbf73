# Parameters of the biloc_localizer node (ros2 run biloc_ros localizer --ros-args --params-file THIS).
# Written by biloc_ros.params.yaml_defaults(); every value here is the default. '/**' applies it to the
# node whatever its name or namespace (-r __node:=... / -r __ns:=...).
"/**":
  ros__parameters:
    # K diffusion samples decoded per scan as one batch; their spread is the pose covariance (K = 1 is allowed: the covariance is then only its floor) [1 .. 256]
    hypotheses: 8
    # DDIM steps per decode (0 = the model file's) [0 .. 1000]
    ddim_steps: 0
    # CPU threads for the kernels and torch [1 .. 256]
    threads: 1
    # noise seed: a window's x_T comes from a generator seeded by (seed, newest stamp) [0 .. 2147483647]
    seed: 0
    # scans with fewer finite points are dropped (too_few_points) [0 .. 100000000]
    min_valid_points: 1000
    # a forward stamp gap beyond this, or a jump back beyond it, resets the window; a stamp older than the newest by less is dropped as out of order (0 = auto: the window's span plus one scan period, 5 P) [0.0 .. 86400.0]
    max_gap_s: 0.0
    # the node drops a scan older than this on its own clock when processing starts (0 = never) [0.0 .. 3600.0]
    max_scan_age_s: 2.0
    # hypotheses spreading more than this (RMS distance from their mean, m) mark the estimate ambiguous [0.0 .. 1000000.0]
    ambiguity_threshold_m: 5.0
    # sensor preset whose ring elevations map rings to image rows (empty = the model's)
    sensor: ""
    # base -> sensor transform [x, y, z, qw, qx, qy, qz] (empty = the model file's)
    # extrinsic: [x, y, z, qw, qx, qy, qz]
    # range-image precision before encoding: float16 rounds as the training cache did (online equals offline evaluation), float32 keeps the projection's values [float16, float32]
    image_dtype: "float16"
    # model file: a deploy file, model file, training checkpoint or run folder (empty = the package's default model, where one ships)
    model: ""
    # frame of the published pose (the model's map frame)
    global_frame: "map"
    # frame whose pose is published (REP 105 base_link)
    base_frame: "base_link"
    # odometry frame; tf_mode map_to_odom publishes global_frame -> odom_frame
    odom_frame: "odom"
    # only clouds with this header.frame_id are used (empty = accept any)
    sensor_frame_id: ""
    # publish the estimate on /tf (needs tf2_msgs)
    publish_tf: false
    # map_to_base: global_frame -> base_frame; map_to_odom: global_frame -> odom_frame, composed with odom_frame -> base_frame from /tf at the cloud's stamp, so that an odometry source keeps owning odom -> base [map_to_base, map_to_odom]
    tf_mode: "map_to_base"
    # also publish the estimate as nav_msgs/Odometry on 'odom' (zero twist, unknown)
    publish_odom: false
    # QoS reliability of the cloud subscription: auto = reliable while every matched publisher is reliable, best effort otherwise (a reliable subscription never matches a best-effort publisher) [auto, reliable, best_effort]
    cloud_reliability: "auto"
    # configure and activate at start (false: wait for lifecycle transitions)
    autostart: true
    # clouds with more points (height x width) are dropped as malformed (huge) before they are decoded [1 .. 1000000000]
    max_cloud_points: 4000000
    # period of /diagnostics on the steady clock (s) [0.05 .. 3600.0]
    diagnostics_period_s: 1.0
