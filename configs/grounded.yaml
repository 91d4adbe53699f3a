# The small config, trained to read the instruction where it decides the path: at intersections.
#
# Launch:   python train.py --config configs/grounded.yaml
#           urbannav closed-loop runs/urbannav_grounded --compare runs/urbannav_grounded_text_blind
# Expect:   builds data/grounded/urbannav_synth (4x the default walks) on first use, trains the
#           policy and its text-blind control for 2000 steps each, prints Table 1. Before intersection
#           decisions the policy predicts the side of the turn from the instruction (see
#           `urbannav decision-windows RUN_DIR`), which configs/small.yaml does not.
#           For the closed loop, configs/grounded_closed_loop.yaml adds the corner changes and 4x the steps.
#
# Why each change (docs/research/grounding.md):
#   synth.walks_per_city 192   with 48 walks a city the policy memorises each training walk's turns
#                              (as right with shuffled instructions as with the true ones)
#   model.dropout 0.1          the same: less memorisation
#   train.decision_share 0.5   half the samples start at a decision window (straight context, a
#                              turn ahead, the goal in view of a context frame) instead of 4% of them
#   model.goal_head            a head on the FiLM-modulated current frame points at the named goal:
#                              from that frame alone only the text tells which landmark it is
data:
  dataset: urbannav_synth
  root: data/grounded
synth:
  walks_per_city: 192
model:
  fusion: film
  attn_dim: 128
  num_layers: 2
  num_heads: 4
  pose_token: true
  dropout: 0.1
  goal_head: true
loss:
  w_heading: 1.0
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-2
  warmup_steps: 200
  grad_clip: 1.0
train:
  name: urbannav_grounded
  batch_size: 64
  steps: 2000
  eval_every: 1000
  log_every: 100
  controls: [text_blind]
  decision_share: 0.5
eval:
  batch_size: 256
  samples_per_goal: 4
