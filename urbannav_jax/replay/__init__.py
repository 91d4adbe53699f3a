"""Offline replay of the navigation loop over recorded frames, videos, ROS bags or stored trajectories.

    python -m urbannav_jax.replay BUNDLE --frames DIR_OR_VIDEO --instruction "..." --out OUT
    urbannav replay BUNDLE --store data/urbannav_synth/test_unseen --trajectory ID --out OUT

``main(argv)`` is the command (``replay/cli.py``); ``loop.run_replay`` the library function.
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from urbannav_jax.replay.cli import main as cli_main

    return cli_main(argv)
