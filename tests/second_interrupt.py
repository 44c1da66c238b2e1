"""A second Ctrl-C that arrives while a run folder is being saved (shared by the interrupt tests)."""
from __future__ import annotations

import os
import signal


def interrupt_again_while_saving(monkeypatch) -> None:
    """Make ``vbm.io.run_outputs.write_run_folder`` send this process SIGINT as it starts: the
    impatient second Ctrl-C, which must wait until run.json is written."""
    import vbm.io.run_outputs as run_outputs

    real = run_outputs.write_run_folder

    def write_with_second_interrupt(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        return real(*args, **kwargs)

    monkeypatch.setattr(run_outputs, "write_run_folder", write_with_second_interrupt)
