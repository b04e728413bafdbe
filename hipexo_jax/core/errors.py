"""The failures a run expects, and the exit codes the CLI and the study scripts give them.

0 done; 2 bad input (`ValueError`: nothing was built or written); 3 the output folder is locked
by another run (`Locked`: nothing was written); 4 an output path that cannot be written
(`OutputError`: checked before any work; mid-run, finished chunks are kept and no temporary file
is left); 5 the cluster (`ClusterError`: a scheduler that cannot be reached, or a chunk's task that
failed on a worker for a reason in its data; finished chunks are kept); 130 interrupted (Ctrl-C; finished chunks are
kept). Every error is one line;
HIPEXO_DEBUG=1 shows the traceback too (`cli.guard.guarded`).
"""

EXIT_BAD_INPUT, EXIT_LOCKED, EXIT_OUTPUT, EXIT_CLUSTER, EXIT_INTERRUPTED = 2, 3, 4, 5, 130


class OutputError(RuntimeError):
  """An output path that cannot be written (wrong type, permissions, space): one line, exit 4."""


class Locked(RuntimeError):
  """Another process is writing into the study folder (its pid in the message): exit 3."""


class ClusterError(RuntimeError):
  """A scheduler that cannot be reached, or a task that failed on a worker (`study.cluster`): exit 5."""
