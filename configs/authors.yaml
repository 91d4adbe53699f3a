# The authors' published runs, choice by choice: their FiLM model over the current image
# (UrbanNavFiLM), their losses, optimiser, schedule and batch. Each line says where it comes from
# in their repository: configs/urbannav_train.yaml (cfg), train.py, launch/urbannav_train.sh,
# model/urban_film.py, utils/urbannav_trainer.py, utils/setup_utils.py.
#
# Launch on the real data (a feature store with frames: `python -m urbannav_jax.extract ... --frames 224`):
#   python train.py --config configs/authors.yaml
# Size it first:  urbannav summary --config configs/authors.yaml   (84,226,833 parameters, the
# count of the authors' parameters their forward pass reads).
#
# What stays different from their runs: BatchNorm statistics are over the global batch of 128
# (theirs: per GPU, 16, as DDP without SyncBatchNorm computes them); the running variance is the
# biased one; the data order and the dropout masks are this project's.
data:
  dataset: urbannav
  val_fraction: 0.1          # cfg data.split: 0.9 of the shuffled train list trains (utils/setup_utils.py)
  frame_size: 224            # the trainer squashes the 350x630 crop to 224x224 (utils/urbannav_trainer.py TF.resize)
sampler:
  context: 8                 # cfg context_size
  pred: 8                    # cfg len_traj_pred
  search_lower: 10           # cfg data.search_lower_bound
  search_upper: 60           # cfg data.search_upper_bound
  arrived_prob: 0.3          # cfg data.arrived_prob
  input_noise: 0.1           # cfg data.input_noise
model:
  fusion: film_image         # cfg model.feature_fusion: film = UrbanNavFiLM, FiLM CNN on the current image (model/urban_film.py)
  attn_dim: 1024             # cfg model.attn_dim
  num_layers: 4              # cfg model.num_attn_layers
  num_heads: 8               # cfg model.num_attn_heads
  ff_factor: 4               # cfg model.ff_dim_factor
  dropout: 0.1               # torch's TransformerEncoderLayer default: cfg `dropout: 0` is never passed to it (model/urban_film.py)
  num_freqs: 6               # cfg model.num_freqs (its pose embedding is built but unused by the film forward)
  fusion_norm: batch         # BatchNorm1d in text_compress and the fusion MLP (model/urban_film.py)
  decoder_dims: [256, 128, 64, 32]  # mlp_decoder (model/urban_film.py)
  film: true                 # FiLMNetwork conditions the CNN on the text (model/urban_film.py)
  hallucination: true        # feature_pred = output tokens 1..8, MSE vs the next frames (utils/urbannav_trainer.py)
  pose_token: false          # the film forward appends no pose token (model/urban_film.py)
  orientation_head: false    # no heading head; their direction loss is the cosine of predicted vs GT waypoints (utils/urbannav_trainer.py)
  image_size: 224            # TF.resize(curr_frame, (224, 224)) (utils/urbannav_trainer.py); film_feat_size 4096 = 1024 x 2 x 2
  image_channels: 128        # FiLMNetwork(8, 128, 512) (model/urban_film.py)
  image_blocks: 8            # FiLMNetwork(8, 128, 512) (model/urban_film.py)
  image_widths: [256, 512, 1024, 1024]  # IntermediateFeatureExtractor (model/urban_film.py)
  dtype: float32             # their runs are float32 (train.py: no autocast)
loss:
  w_reg: 1.0                 # waypoint_loss weight 1 (utils/urbannav_trainer.py)
  w_ori: 5.0                 # cfg train.direction_loss_weight
  w_arr: 1.0                 # cfg train.arrived_loss_weight
  w_hall: 0.1                # cfg train.feature_loss_weight
  w_heading: 0.0             # no orientation head, no heading loss
  reg_form: l1               # F.l1_loss (utils/urbannav_trainer.py)
  hall_form: mse             # F.mse_loss (utils/urbannav_trainer.py)
optim:
  lr: 1.0e-4                 # cfg train.lr, AdamW (cfg train.optimizer)
  weight_decay: 1.0e-2       # cfg train.weight_decay
  b1: 0.9                    # torch AdamW default betas (utils/setup_utils.py passes none)
  b2: 0.999
  warmup_steps: 0            # no warmup (utils/setup_utils.py)
  grad_clip: 0.0             # no clipping (utils/urbannav_trainer.py)
  schedule: authors_cosine   # CosineAnnealingLR stepped every batch (utils/setup_utils.py, utils/urbannav_trainer.py)
  authors_t_max: 100         # T_max = cfg epochs (utils/setup_utils.py)
train:
  name: urbannav_authors
  seed: 0                    # cfg seed
  batch_size: 128            # global: 8 GPUs (launch/urbannav_train.sh) x cfg batch_size 16 per GPU (train.py DistributedSampler)
  epochs: 100                # cfg epochs
  log_every: 500             # cfg log_freq
eval:
  mode: official             # the published numbers are their test.py per-batch means
  official_batch_size: 16    # their test loader: cfg batch_size 16, drop_last (test.py)
