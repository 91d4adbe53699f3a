"""Building an official-layout dataset from walking videos (docs/REFERENCE.md, "Data construction").

The stages, in order, each a module with a ``main(argv)`` behind an ``urbannav`` subcommand:

- clips and 1 FPS frames: ``urbannav_jax.official.video`` (``split_video``);
- ``trajectories``: visual-odometry poses (TUM / COLMAP / CSV) -> ``traj_data.txt`` per clip at
  5 Hz, each clip relative to its first pose (``import_poses``; ``urbannav import-poses``);
- ``filter``: the robot-compatible rules (camera pitch, view vs motion, crowds) with a report
  (``filter_dataset``; ``urbannav filter-report``); ``detectors`` holds the person detectors;
- annotation, review and the end-to-end build (``vlm``, ``annotate``, ``review``, ``build``).

Nothing is imported here: each stage pulls in OpenCV or ONNX Runtime only when it runs.
"""
