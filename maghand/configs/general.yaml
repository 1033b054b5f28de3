# The generalist: any hand motion over the whole working volume, any hand and device within
# the ranges of maghand.sim.variation.Variation, trained on windows simulated on the fly.
# Every value here is this project's choice (the paper has no such model).

kind: general   # paper: trained on recorded sessions, the paper's protocol; general: on a simulated stream

simulator:                # the nominal tracker the variation is drawn around (maghand.sim.simulator.SimulatorConfig)
  snr_db: 40.0            # reference only: the stream draws the SNR from variation.snr_db
  hand_side: right
  fingertip_mounting: nail

variation:                # per-clip randomisation (maghand.sim.variation.Variation; documented there)
  left_fraction: 0.5
  hand_scale: [0.88, 1.12]
  mount_offset_m: 0.0015
  mount_tilt_deg: 5.0
  coil_gain: 0.03
  marker_gain: 0.10
  snr_db: [32.0, 52.0]
  background_sigmas: 2.0
  drift_sigmas: 1.0
  excitation_jitter: 0.002
  crosstalk: 0.01
  rate_hz: [30.0, 120.0]
  object_fraction: 0.0     # clips with a random object near the hand (general_objects.yaml)

stream:
  clips_per_batch: 4        # clips simulated per batch, each with its own hand and device
  windows_per_clip: 64      # consecutive windows of one clip in a batch
  batches_per_epoch: 400    # an epoch is 102,400 new windows
  validation_clips: 96      # fixed validation set: 6,144 windows from its own seed
  parallel_calls: 2         # batches simulated in parallel (tf.data map)
  prefetch: 4

preprocess:
  history: 5
  history_padding: edge

model:
  architecture: scale_free              # paper | scale_free | per_marker (results/general/architectures.md)
  conv_filters: [128, 256, 256, 256]   # narrower than the paper's: as accurate per window, 2-3x faster
  kernel_size: 2
  pooling: [average, max, null, null]
  padding: same
  marker_filters: [32, 64, 128, 128]   # per_marker: the CNN shared by the markers (3x3 kernels)
  marker_units: 256
  dense_units: [512]
  head_units: 256
  n_markers: 7

training:
  loss: mae
  optimizer: adam
  learning_rate: 0.001
  warmup_batches: 200
  final_learning_rate_fraction: 0.02
  epochs: 110             # 11.3 M simulated windows, about 70 minutes on 2 CPU cores
  jit_compile: true
  seed: 0
  initial_run: null       # a finished run to start from (fine-tuning), or null
  recorded_fraction: null # with train.py --recording: share of each batch drawn from the unit's labelled windows
  label_max_residual: null  # ... whose refined residual (noise units) is at most this (configs/adapt.yaml),
  label_residual_quantile: null  # ... or among this best-explained share of the recording's frames,
  label_residual_quantile: null  # ... or among this best-explained share of the recording's frames
  recorded_fraction: null # with train.py --recording: share of each batch drawn from the unit's labelled windows
  label_max_residual: null  # ... whose refined residual (noise units) is at most this (configs/adapt.yaml),
  label_residual_quantile: null  # ... or among this best-explained share of the recording's frames,
  label_residual_quantile: null  # ... or among this best-explained share of the recording's frames
