"""A user-mode Linux guest with SocketCAN, for machines whose own kernel has no CAN.

Containers and CI runners usually cannot load kernel modules, and many kernels are built without CAN. User-mode
Linux (UML) is a Linux kernel that runs as an ordinary process: started with the host's file system as its root
(hostfs), it sees the same Python, the same checkout and the same virtualenv, and it has its own network stack
with the ``vcan`` and ``can-gw`` modules. :func:`hil.guest.uml.run` boots one, creates ``vcan0`` and ``vcan1``,
runs one command in it and returns the command's exit status; ``hil guest`` is the command-line face of it and
``tests/conftest.py`` uses it to run the tests marked ``vcan`` where the host has no vcan.

:mod:`hil.guest.fetch` installs a kernel that boots here when the distribution's does not.
"""
