"""What goes on the wire: the DBC compiled into a codec, E2E protection and its receiver, plausibility, bus
load. Pure apart from reading the DBC file: no bus, no clock."""
