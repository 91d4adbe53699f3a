"""Grounding: training and checking a policy on the decisions the instruction settles
(docs/research/grounding.md).

- ``decisions.py``: decision windows and their share of the training starts (``train.decision_share``),
  a ``StartRule`` of the training stream;
- ``recorded.py``: a policy's own closed-loop states mixed into the stream (``train.dagger_samples``,
  ``train.dagger_share``), a ``MixedSource``;
- ``dagger.py`` (``urbannav dagger``): records those states in the closed loop;
- ``decision_windows.py`` (``urbannav decision-windows``): open-loop turn-side accuracy at the
  test walks' intersections.

Importing this package registers its stream extensions (the ``urbannav_jax.projects`` entry point).
"""

from urbannav_jax.data.extensions import register_stream_extension
from urbannav_jax.projects.grounding import decisions, recorded

register_stream_extension("grounding.decisions", decisions.start_rule)
register_stream_extension("grounding.recorded", recorded.mixed_source)
