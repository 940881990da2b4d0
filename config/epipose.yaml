# Parameters of the epipose nodes, as a ROS 2 params file:
#   ros2 run epipose_ros detector_node --ros-args --params-file config/epipose.yaml
#   epipose pipeline BAG --out OUT.mcap --params config/epipose.yaml
# `cameras` is filled in by `epipose pipeline` from the bag; set it here for live rigs.
detector:
  ros__parameters:
    cameras: [cam0, cam1, cam2, cam3]
    backend: mediapipe          # mediapipe | mediapipe_tasks | ground_truth | torch
    max_people: 4               # mediapipe: the most people looked for per image (1: one person)
    tiles: 3                    # mediapipe: detector windows along the long side, besides the frame
    detect_every: 10            # mediapipe: frames between detector runs while all are followed
    landmark_passes: 2          # mediapipe: landmark passes for a new person (1 | 2)
    tracking_horizon: 30        # mediapipe: frames a lost person is looked for where they were
    image_transport: raw        # raw (sensor_msgs/Image) | compressed
    reliable_images: false      # true to replay a bag without losing frames
    image_queue_depth: 5        # images kept per camera in the subscription (keep last)
    max_image_pixels: 40000000  # larger images are refused (compressed: before decoding)
    queue_size: 2               # images waiting per camera for the model (round robin); the
                                # oldest are dropped and counted per camera
    noise_px: 0.0               # ground_truth backend only
    seed: 0
    checkpoint: ""              # torch backend: a 2D checkpoint (ours or the authors' MPII one)
    device: cpu                 # torch backend: cpu | cuda | cuda:N | mps
    diagnostics_period_s: 1.0
calibration:
  ros__parameters:
    cameras: [cam0, cam1, cam2, cam3]
    rig_frame: epipose_rig      # /tf_static: camera 0's optical frame under this name, parent of all
    min_frames: 100             # varied frames before self-calibration
    max_frames: 2000
    min_motion_px: 1.0
    min_cameras: 2
    max_reprojection_px: 15.0
    person_height: 1.7          # metres; 0 keeps the unit baseline
    calibration_keypoints: auto # auto | h36m | all
    min_confidence: 0.3
    triangulation: robust       # labels: robust | dlt | median | polynomial
    slop_ms: 15.0
    partial_timeout_ms: 100.0
    camera_stopped_ms: 100.0
    arrival_grace_ms: 500.0     # a camera still delivering (wall clock) is waited for, late or not
    calibration_file: ""        # e.g. rig.json, written after each calibration
    estimate_intrinsics: false  # find every focal length from the people (a K of zeros: always)
    extrinsics_file: ""         # a known calibration: skips self-calibration
    publish_markers: true
    backlog: 3000               # sets kept until calibrated; beyond, the oldest are dropped (counted)
    max_stamp_lead_ms: 5000.0   # a pose2d stamped further ahead of the other cameras is refused
    time_jump_back_ms: 1000.0   # a pose2d this far behind its camera's last: the bag looped, start over
    time_offsets_ms: []         # known clock offsets vs camera 0, one float per camera; []: estimated
    max_time_offset_ms: 200.0   # offsets are searched within +-this
    association_px: 20.0        # one person's detections lie this close to each other's epipolar lines
    refine_after_join: true     # a camera joined at run time: the whole rig recalibrated once it saw min_frames
    watch_cameras: true         # once calibrated, re-estimate alone a camera that departs (bumped)
    drift_window: 30            # labelled sets each camera's leave-one-out error is judged over
    drift_ratio: 2.0            # departed: this many times the other cameras' error...
    drift_min_error_px: 5.0     # ...and over this
    drift_patience: 3           # sets departed before the camera is named and left out
    drop_departed_views: true   # leave out of one set a view departed in that set alone
    label_hold_sets: 30         # labels wait this many sets: a camera named bumped leaves them too
    resection_sets: 30          # sets of the named camera's detections it is re-estimated from
    resection_threshold_px: 20.0 # a detection this close to the re-estimate agrees with it
    resection_min_inliers: 0.5  # share of its detections that must agree, else refused
    resection_max_error_px: 10.0 # median error of those that agree, else refused
    diagnostics_period_s: 1.0
trainer:
  ros__parameters:
    cameras: [cam0, cam1, cam2, cam3]
    dataset_dir: epipose_dataset  # the on-disk sample store (grows; never held in memory)
    run_dir: epipose_run          # last.pt goes here
    model_kind: lifter            # lifter (2D keypoints to 3D) | image (the paper's network)
    input_size: 128               # crop side; 256 as in the paper on a GPU
    backbone: 18                  # ResNet 18 | 34 | 50
    depth_bins: 64
    min_samples: 64               # samples before training starts
    batch_size: 32                # image network; the lifter draws 256 pairs a step
    max_steps: 0                  # 0: train as long as the node runs
    training_enabled: true        # false: collect samples only (settable while running)
    checkpoint_period_s: 60.0
    pairing_window: 90            # stamps an image waits for its label
    image_transport: raw          # raw | compressed
    reliable_images: false        # true: reliable (lockstep replay); false: sensor-data QoS
    image_queue_depth: 5          # images kept per camera in the subscription (keep last)
    max_image_pixels: 40000000    # larger images are refused (compressed: before decoding)
    device: cpu                   # cpu | cuda | cuda:N | mps
    init_checkpoint: ""           # image model: start from these weights (e.g. synthetic)
    diagnostics_period_s: 1.0
inference:
  ros__parameters:
    camera: cam0
    checkpoint: epipose_run/last.pt
    backend: torch                # torch | onnxruntime (checkpoint: a .onnx from epipose export)
    person_height: 1.7            # metres; the monocular model has no scale of its own
    reload_period_s: 1.0          # looks for a newer checkpoint this often
    input_wait_s: 0.2             # an image waits this long for its pose2d and camera_info
    image_transport: raw          # raw | compressed
    reliable_images: false        # true: reliable (lockstep replay); false: sensor-data QoS
    image_queue_depth: 5          # images kept in the subscription (keep last)
    max_image_pixels: 40000000    # larger images are refused (compressed: before decoding)
    device: cpu                   # cpu | cuda | cuda:N | mps
    refinement: ""                # a refinement unit from `epipose refine`; empty: none
    left_right_continuity: true   # undo a sudden left/right swap of a 2D pose (lifter)
    smoothing: false              # One Euro filter over each person's joints (epipose live: on)
    smoothing_min_cutoff_hz: 1.0  # its cut-off at rest: lower is smoother, with more lag
    smoothing_beta: 0.5           # how fast the cut-off rises with speed (per m/s)
    smoothing_derivative_cutoff_hz: 1.0
    smoothing_forget_s: 1.0       # a person unseen this long starts afresh
    diagnostics_period_s: 1.0
