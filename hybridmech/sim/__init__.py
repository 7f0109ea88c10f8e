"""The simulator: mechanisms and their perturbations, scenarios, the controller, reference
motions and the 1 kHz fieldbus loop that logs them (numpy on ``mujoco.batch``, or compiled in
``native/``), block by block, as the dataset's channels.

Reading order: ``family`` and ``mechanism`` (the models), ``perturb``, ``scenario``,
``episodes`` (tasks and their random streams), ``inputs`` (a chunk's one input contract),
``numpy_loop`` / ``native`` (the cycle), ``post`` (channels, checks, ``stats``), ``chunk``
(the driver that ties them together).
"""
