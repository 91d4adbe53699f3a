"""Scoring trained models and reference predictors on the fixed evaluation sets.

    predictions.py  model inputs -> predictions (the policy on device, params placed once)
    scoring.py      predictions -> exact / metres / official metrics per split
    baselines.py    non-learned predictors (constant velocity)
    rescore.py      `urbannav tables`: re-score finished run directories into Table 1 / Table 3

Everything here takes opened ``FeatureStore`` objects and never trains; ``urbannav_jax.training``
calls it for validation and for the final scores.
"""
