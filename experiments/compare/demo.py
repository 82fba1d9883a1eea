"""The benchmark at the main job's size (`experiment.demo`): the three models and the references on the
same two unseen cars, one table and one sample grid, in a few minutes on 2 cores.

    NVS_COMPARE_ROOT=out/compare NVS_DEMO_STEPS=150 .venv/bin/python experiments/compare/demo.py run --main --lanes 2

Everything (data, work dirs, records, table, figures) is written under ``$NVS_COMPARE_ROOT`` (default
``out/compare``); ``NVS_DEMO_STEPS`` sets SynSin's and the GAN's steps (default 150).
"""

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from experiment import demo  # noqa: E402

from nvs_jax import experiment as ex  # noqa: E402

if __name__ == "__main__":
    root = os.environ.get("NVS_COMPARE_ROOT", "out/compare")
    sys.exit(ex.main(demo(root, int(os.environ.get("NVS_DEMO_STEPS", "150"))), spec_path=__file__))
