kind: general
simulator:
  snr_db: 40.0
  hand_side: right
  fingertip_mounting: nail
variation:
  left_fraction: 0.5
  hand_scale:
  - 0.88
  - 1.12
  mount_offset_m: 0.0015
  mount_tilt_deg: 5.0
  coil_gain: 0.03
  marker_gain: 0.1
  snr_db:
  - 32.0
  - 52.0
  background_sigmas: 2.0
  drift_sigmas: 1.0
  excitation_jitter: 0.002
  crosstalk: 0.01
  rate_hz:
  - 30.0
  - 120.0
  object_fraction: 0.5
stream:
  clips_per_batch: 4
  windows_per_clip: 64
  batches_per_epoch: 400
  validation_clips: 96
  parallel_calls: 2
  prefetch: 4
preprocess:
  history: 5
  history_padding: edge
model:
  architecture: scale_free
  conv_filters:
  - 128
  - 256
  - 256
  - 256
  kernel_size: 2
  pooling:
  - average
  - max
  - null
  - null
  padding: same
  marker_filters:
  - 32
  - 64
  - 128
  - 128
  marker_units: 256
  dense_units:
  - 512
  head_units: 256
  n_markers: 7
training:
  loss: mae
  optimizer: adam
  learning_rate: 0.0003
  warmup_batches: 100
  final_learning_rate_fraction: 0.02
  epochs: 20
  jit_compile: true
  seed: 1
  initial_run: models/general
