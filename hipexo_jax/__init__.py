"""hipexo_jax: population studies of hip-exoskeleton personalization in MuJoCo MJX."""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" to stdout when the optional Warp backend is absent;
# keep stdout clean for `--json` output by importing it once here, quietly.
with _contextlib.redirect_stdout(_io.StringIO()):
  from mujoco import mjx as _mjx  # noqa: F401

__version__ = "0.1.0"
