"""Soak of the shipped remote-plant setup (issue 9, finding 13): ``piezo-hil plant`` +
``serve --config configs/daemon_remote.toml``, armed and commanded for ``PIEZO_HIL_SOAK_S``
(default 600 s), must hold 0 faults and lose no sample. Opt-in: ``pytest -m soak``.

The figures (and a control process's own stalls) are printed; ``tools/remote_soak.py`` is
the same check from the shell.
"""

from __future__ import annotations

import json
import os

import pytest

from tools.remote_soak import remote_soak

SOAK_S = float(os.environ.get("PIEZO_HIL_SOAK_S", "600"))


@pytest.mark.soak
@pytest.mark.timeout(SOAK_S + 600)
def test_the_shipped_remote_plant_setup_holds_without_a_fault(tmp_path):
    out = remote_soak(SOAK_S, folder=tmp_path, log=lambda line: print(line, flush=True))
    print(json.dumps(out, indent=2))
    assert out["faults"] == 0 and out["lost_samples"] == 0, out["fault_causes"]
    assert out["state_at_end"] == "armed"
