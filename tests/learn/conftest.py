"""The learning tests run their models in this process: one compute thread, since the tests run
beside other processes on a 2-core machine and oversubscribed OpenMP threads slow small models
down by an order of magnitude."""

import torch

torch.set_num_threads(1)
