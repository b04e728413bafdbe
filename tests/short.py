"""The suite's one short protocol and chunk shape. Every test that runs whole protocol loops uses
them (directly, as TOML, or through the README's example), so each loop shape compiles once per
test run and, through the session's compile cache (conftest.py), once for the subprocesses too.

2 s zero-torque, 2 ramp cycles, 2-cycle windows, a policy update every 3 samples, stop after 3
windows in tolerance, 12 s cap: the paper's code paths, a few thousand times fewer steps.
"""

from hipexo_jax import lspi, protocol

SHORT = protocol.ProtocolConfig(zero_torque_s=2.0, ramp_cycles=2, window_cycles=2, stop_count=3,
                                max_assist_s=12.0, capacity=16, metrics_cycles=4,
                                personalizer=lspi.LSPIConfig(update_period=3))
SHORT_TOML = ("[protocol]\nzero_torque_s = 2.0\nramp_cycles = 2\nwindow_cycles = 2\nstop_count = 3\n"
              "max_assist_s = 12.0\ncapacity = 16\nmetrics_cycles = 4\n"
              "[protocol.personalizer]\nmethod = \"lspi\"\nupdate_period = 3\n")
CHUNK = 4  # subjects per compiled chunk in study tests
