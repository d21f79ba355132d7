# --robot: tag.id
# tag36h11 has 587 tags (0..586); a 21-digit id reached the renderer
name: acrobot
description: ACROBOT reconstructed from Zake et al. (RA-L 2020) and the ACROBOT model
  shipped with CASPR; base origin at the centre of the floor, z up.
assumptions:
  geometry.exit_points_m: CASPR's ACROBOT exit points (frame-corner origin) shifted
    by (-0.5675, -0.5675, 0) so the base origin is the floor centre, as the paper's
    poses imply.
  geometry.anchor_points_m: CASPR's ACROBOT anchor pattern (a larger platform) scaled
    per axis into the paper's 0.10 x 0.10 x 0.07 m platform, centred on the platform
    frame (crossed cables; smallest singular value of A about 0.08 at the paper's
    poses).
  platform.center_of_mass_m: assumed at the platform frame origin.
  cables.tension_min_n: 'small lower bound: with every exit point above the platform,
    5 N already empties most of the static workspace.'
  cables.max_speed_m_s: assumed winch speed limit.
  cables.winch_lag_s: assumed time constant of the drives' velocity loop.
  camera.intrinsics: assumed 640x480 camera, 600 px focal length, no distortion.
  camera.hand_eye: 'camera 0.03 m below the platform centre looking down, its x axis
    opposite the platform''s: this reproduces the paper''s measured initial tag pose
    (cpo) to 2 cm and 3 deg from its initial platform pose, and puts the lens 0.09
    m above the tag at the paper''s goal.'
  tag.size_m: assumed 4 cm black square.
  tag.id: assumed tag id 0.
  adapters.acrobot.interface: assumed SocketCAN adapter on the control PC.
  adapters.acrobot.channel: assumed CAN interface name can0.
  adapters.acrobot.bitrate: assumed 1 Mbit/s, the usual rate of CiA 402 servo drives.
  adapters.acrobot.mode: assumed the drives support cyclic synchronous velocity (mode
    9); use pv (profile velocity, mode 3) for drives that do not.
  adapters.acrobot.drives: assumed node ids 1-8 in cable order, 20 mm drum radius,
    10:1 gear, 4096-count motor encoders, alternating winding direction, zero length
    offsets (to be set by homing) and the profile's 0.2 m/s speed limit; drives taking
    target and actual velocity (0x60FF, 0x606C) in encoder counts/s, max motor speed
    (0x6080) in rpm, and supporting the abort connection option (0x6007). The drives'
    make is not published.
  adapters.acrobot.camera: runs pair the winches with the camera of the v4l section
    below.
  adapters.v4l.device: assumed the platform camera is the first V4L2 device; prefer
    its /dev/v4l/by-id/ path on the robot PC.
  workspace: 'inside the frame, 5 cm from the floor and clear of the pulleys: the
    platform estimate leaving this box stops the run.'
geometry:
  exit_points_m:
  - - -0.4725
    - -0.5275
    - 1.165
  - - -0.5225
    - -0.4675
    - 1.165
  - - -0.5225
    - 0.4725
    - 1.165
  - - -0.4725
    - 0.5275
    - 1.165
  - - 0.4675
    - 0.5275
    - 1.165
  - - 0.5175
    - 0.4725
    - 1.165
  - - 0.5225
    - -0.4725
    - 1.165
  - - 0.4675
    - -0.5225
    - 1.165
  anchor_points_m:
  - - 0.043
    - -0.05
    - 0.0344
  - - -0.05
    - 0.0424
    - -0.0339
  - - -0.05
    - -0.0429
    - 0.0344
  - - 0.0418
    - 0.05
    - -0.035
  - - -0.046
    - 0.05
    - 0.035
  - - 0.05
    - -0.0429
    - -0.0344
  - - 0.0497
    - 0.0438
    - 0.0344
  - - -0.0415
    - -0.05
    - -0.0344
platform:
  mass_kg: 1.5
  center_of_mass_m:
  - 0.0
  - 0.0
  - 0.0
cables:
  tension_min_n: 0.5
  tension_max_n: 80.0
  max_speed_m_s: 0.2
  winch_lag_s: 0.05
camera:
  intrinsics:
    width_px: 640
    height_px: 480
    fx: 600.0
    fy: 600.0
    cx: 319.5
    cy: 239.5
    distortion: []
  hand_eye:
  - 0.0
  - 0.0
  - -0.03
  - 180.0
  - 0.0
  - 180.0
tag:
  family: tag36h11
  id: 100000000000000000000
  size_m: 0.04
workspace:
  min_m:
  - -0.45
  - -0.45
  - 0.05
  max_m:
  - 0.45
  - 0.45
  - 1.0
adapters:
  sim:
    kind: sim
    noise:
      center_px: 0.1
      translation_rel: 0.001
      rotation_deg: 0.03
    lag: true
    substeps: 1
  acrobot:
    kind: canopen
    interface: socketcan
    channel: can0
    bitrate: 1000000
    mode: csv
    master_node_id: 127
    camera: v4l
    drives:
    - node_id: 1
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: 1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    - node_id: 2
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: -1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    - node_id: 3
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: 1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    - node_id: 4
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: -1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    - node_id: 5
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: 1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    - node_id: 6
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: -1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    - node_id: 7
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: 1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    - node_id: 8
      drum_radius_m: 0.02
      gear_ratio: 10.0
      counts_per_rev: 4096
      direction: -1
      length_offset_m: 0.0
      speed_limit_m_s: 0.2
    master_heartbeat_ms: 50
    master_heartbeat_timeout_ms: 200
    drive_heartbeat_ms: 50
    drive_heartbeat_timeout_ms: 200
  v4l:
    kind: v4l
    device: /dev/video0
    fourcc: MJPG
    fps: 30.0
    detector: pupil
  hil:
    kind: hil
    mode: csv
