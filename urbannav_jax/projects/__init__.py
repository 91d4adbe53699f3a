"""Research projects: each builds on the core (config, data, models, training, evaluation) and
plugs into it through the core's extension points; the core imports none of them
(docs/ARCHITECTURE.md, "Layers" and "Extension points"). A project announces itself in
pyproject.toml's ``urbannav_jax.projects`` entry points, which ``data/extensions.py`` imports.

- ``grounding/``: does the policy read the instruction where it matters? Decision windows, DAgger
  samples from the closed loop, and their checks (docs/research/grounding.md).
"""
