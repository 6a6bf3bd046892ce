"""One torch thread in each pytest process: `make test` runs one process per core (pytest-xdist), and torch's
default of a thread per core oversubscribes them (a batch-1 forward pass of the policy took ~5 ms instead of
microseconds, most of the suite's time, where two processes each ran two threads). A test of thread handling
sets the count it needs and puts it back."""

import torch

torch.set_num_threads(1)
