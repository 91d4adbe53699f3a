# configs/grounded.yaml with what it takes to read the instruction near the corners, trained four
# times as long: the recipe measured in closed loop.
#
# Launch:   python train.py --config configs/grounded_closed_loop.yaml
#           urbannav closed-loop runs/urbannav_grounded_closed_loop \
#               --compare runs/urbannav_grounded_closed_loop_text_blind --pedestrian-collisions none
# Expect:   shares data/grounded with configs/grounded.yaml (built on first use), trains the policy
#           and its text-blind control for 8000 steps each (42 minutes on a 2-core CPU shared
#           with a second such job).
#
# Why each change from configs/grounded.yaml (docs/research/grounding.md, and its section "In
# closed loop: the side on the approach, and the agent's own states"):
#   model.film_context true    near a corner the goal is mostly in an earlier frame, not the current
#                              one: every context frame is FiLM-modulated, so the text can find it
#   sampler.context 12         8 frames cover 11 m of walk; 12 keep the frames from where the
#                              walker chose the turn
#   model.waypoint_modes 3     one regressed path averages the walkers' ways at a corner; three
#                              paths and a score for each keep the turn
#   train.steps 8000           validation AOE still falls at 2000 and at 4000 steps; at 4000 the
#                              policy succeeds on routes with a decision but takes the turns in
#                              sight no more often than its control, at 8000 it takes more on
#                              every seed (3 seeds: 53% against 39%)
data:
  dataset: urbannav_synth
  root: data/grounded
synth:
  walks_per_city: 192
sampler:
  context: 12
model:
  fusion: film
  attn_dim: 128
  num_layers: 2
  num_heads: 4
  pose_token: true
  dropout: 0.1
  goal_head: true
  film_context: true
  waypoint_modes: 3
loss:
  w_heading: 1.0
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-2
  warmup_steps: 200
  grad_clip: 1.0
train:
  name: urbannav_grounded_closed_loop
  batch_size: 64
  steps: 8000
  eval_every: 4000
  log_every: 100
  controls: [text_blind]
  decision_share: 0.5
eval:
  batch_size: 256
  samples_per_goal: 4
