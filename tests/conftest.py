"""Shared test configuration. pytester runs the hil_candump plugin in an isolated inner session; vcan_tier runs
the tests marked vcan natively, in a user-mode Linux guest, or skips them with the reason."""

pytest_plugins = ["pytester", "vcan_tier"]
