"""CAN-less simulation, pure: the lockstep loop of the paper's experiments and the experiments themselves."""
