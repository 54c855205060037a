#!/usr/bin/env python
"""Train an agent from the command line; see ``python scripts/train.py --help``.

Example:
    python scripts/train.py --algo sac --env mbrl/PendulumSwingUp-v0 --total-timesteps 20000 \
        --seed 0 --json-summary results/baselines/sac_swingup_s0.json
"""

from __future__ import annotations

import sys

from mbrl_agents.training import main

if __name__ == "__main__":
    sys.exit(main())
