behavior:
  window: 8
  batch_size: 16
  steps: 400
  lr: 0.0003
  weight_decay: 1.0e-06
  val_fraction: 0.15
  val_windows: 128
  eval_every: 100
  seed: 0
  device: cpu
  encoder:
    num_points: 512
    state_dim: 7
    action_dim: 7
    d_model: 256
    out_dim: 256
    n_layers: 2
    n_heads: 4
    dropout: 0.1
    ff_dim: 1024
    max_timesteps: 512
    pointnet_dims:
    - 64
    - 128
    - 256
    state_hidden_dim: 64
    token_hidden_dim: 256
    pointnet_chunk: 0
  decoder:
    num_points: 512
    state_dim: 7
    action_dim: 7
    embed_dim: 256
    pointnet_dims:
    - 64
    - 128
    - 256
    state_hidden_dim: 64
    obs_proj_dim: 128
    act_proj_dim: 128
    hidden_dims:
    - 256
    - 256
align:
  variant: fine_num
  batch_size: 20
  steps: 600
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
policy:
  variant: fine_num
  preset: cpu
  down_dims: []
  obs_stride: null
  point_frame: null
  batch_size: 32
  steps: 5000
  val_fraction: 0.15
  eval_every: 500
  seed: 0
  device: cpu
  control_period_s: null
  precision: auto
  action_margin: 0.1
  snapshot_steps: []
  cond_noise: 1.0
  optim:
    lr: 0.0003
    betas:
    - 0.95
    - 0.999
    eps: 1.0e-08
    weight_decay: 1.0e-06
    lr_scheduler: cosine
    lr_warmup_steps: 100
    use_ema: true
    ema_inv_gamma: 1.0
    ema_power: 0.75
    ema_max_decay: 0.9999
    ema_min_decay: 0.0
    ema_update_after_step: 0
