"""Shared test settings: one torch thread (small tensors are much faster that way on 2 cores)."""

from __future__ import annotations

import torch

torch.set_num_threads(1)
