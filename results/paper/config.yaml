kind: paper
data:
  dir: data/paper
  protocol: paper
  train_frames: 5120
  eval_frames: 498
  train_seed: 1
  eval_seed: 2
simulator:
  snr_db: 40.0
  hand_side: right
  fingertip_mounting: nail
preprocess:
  history: 5
  history_padding: edge
model:
  conv_filters:
  - 224
  - 448
  - 896
  - 448
  kernel_size: 2
  pooling:
  - average
  - max
  - null
  - null
  padding: same
  dense_units:
  - 512
  - 256
  n_markers: 7
  temporal: raw_history
training:
  loss: mae
  optimizer: adam
  learning_rate: 0.001
  epochs: 400
  batch_size: 128
  jit_compile: true
  test_fraction: 0.1
  test_split: tail
  seed: 0
