# The authors' configuration at official dims (docs/REFERENCE.md, "Training recipe"): the paper's FiLM model,
# attn_dim 1024, 4 pre-norm layers, 8 heads, DINOv2-L/14 (1024-d) and CLIP ViT-B/32 (512-d)
# features, AdamW 1e-4 / wd 1e-2, batch 16 per GPU, 100 epochs, seed 0.
#
# Launch on the real data (feature store built by `python -m urbannav_jax.extract`):
#   python train.py --config configs/official.yaml data.dataset=urbannav train.batch_size=128
# Expect (paper, Table 1, test unseen): AOE 9.22, MAOE 14.99, ADE 0.88, MADE 1.67.
# Variants: model.fusion=mlp (the authors' feature-only model, 63,245,329 parameters + the
# orientation head), model.film=false / model.hallucination=false (Table 3 ablations).
data:
  dataset: urbannav
model:
  fusion: film
  attn_dim: 1024
  num_layers: 4
  num_heads: 8
  ff_factor: 4
  dropout: 0.0
  pose_token: false
loss:
  w_reg: 1.0
  w_ori: 5.0
  w_arr: 1.0
  w_hall: 0.1
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-2
train:
  name: urbannav_official
  batch_size: 16
  epochs: 100
  log_every: 500
