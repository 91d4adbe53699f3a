"""Closed-loop simulation in the embedded benchmark's procedural cities: does a policy reach the
landmark its instruction names?

Modules: ``episodes`` (seeded start / goal / route / instruction sets per split and condition),
``world`` (unicycle, collisions, the benchmark's own features of a pose), ``agents`` (the run's
policy through the runtime Navigator, a random-instruction variant, the scripted oracle),
``rollout`` (one episode), ``scoring`` (success, SPL, collisions; tables), ``video`` (top view),
``cli`` (``urbannav closed-loop RUN_DIR``).
"""


def main(argv: list[str] | None = None) -> int:
    from urbannav_jax.sim.cli import main as cli_main  # lazy: importing the package stays light

    return cli_main(argv)
