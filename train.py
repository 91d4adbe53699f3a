"""Train UrbanNav and print its benchmark table.

    python train.py                                   # the main job: configs/small.yaml on the
                                                      # embedded benchmark (built into data/ on first use)
    python train.py --config configs/official.yaml data.dataset=urbannav train.steps=1000
    python train.py --help                            # every key with its default
"""

from urbannav_jax.cli import train_entry

if __name__ == "__main__":
    train_entry()
