# The paper protocol trained in bfloat16: mixed precision (bfloat16 compute, float32 master
# weights) with the convolutions written as matrix products, which oneDNN runs on this CPU's AMX units; XLA off
# (it does not reach them). The trained models are saved and exported in float32 with Conv2D layers.
base: paper

model:
  conv: matmul

training:
  precision: mixed_bfloat16
  jit_compile: false
