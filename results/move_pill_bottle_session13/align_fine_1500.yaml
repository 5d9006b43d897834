variant: fine
batch_size: 20
steps: 1500
lr: 0.0003
weight_decay: 1.0e-06
val_fraction: 0.15
eval_every: 25
seed: 0
device: cpu
text:
  model: minilm
  max_length: 77
  proj_dim: 256
  lora_r: 16
  lora_alpha: 32
  lora_dropout: 0.1
  cache_dir: ''
  init_seed: 0
loss:
  init_temperature: 0.02
  match_temperature: 0.05
  local_temperature: 0.07
  local_weight: 0.25
  min_temperature: 0.005
  max_temperature: 1.0
  learnable_temperature: true
  chunk_elements: 16777216
  outcome_sigma_m: 0.03
