"""Buses: the loopback broker and its python-can interface, the in-process bus of lockstep runs."""
