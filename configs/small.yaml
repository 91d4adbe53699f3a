# The main job: the small CPU config on the embedded benchmark.
#
# Launch:   python train.py            (this file is the default config)
# Expect:   builds data/urbannav_synth on first use (<= 60 s), trains the policy and its
#           text-blind control, scores constant velocity, prints Table 1; <= 10 min on 2 CPU
#           cores. The policy beats both references on test_unseen AOE and ADE.
data:
  dataset: urbannav_synth
model:
  fusion: film
  attn_dim: 128
  num_layers: 2
  num_heads: 4
  pose_token: true
loss:
  w_heading: 1.0
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-2
  warmup_steps: 200
  grad_clip: 1.0
train:
  name: urbannav_small
  batch_size: 64
  steps: 4000
  eval_every: 1000
  log_every: 100
  controls: [text_blind]
eval:
  batch_size: 256
  samples_per_goal: 4  # ~1,600 test_unseen samples: enough to separate the text-blind control
