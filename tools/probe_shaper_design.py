"""A paced sim daemon, armed, asked for the costliest robust design (omega_band_percent 50, zeta_band
[0.01, 10], vibration_percent 0.1): prints the design time and the loop's state, late blocks, lost samples
and lateness over it. Run: python tools/probe_shaper_design.py"""
import time, tempfile
from pathlib import Path
from piezo_hil.testing import DaemonProcess, free_port
wd = Path(tempfile.mkdtemp())
with DaemonProcess(None, rig="probe", runs=wd/"runs", listen=f"tcp/127.0.0.1:{free_port()}", log_path=wd/"d.log") as d:
    c = d.client()
    print(c.command({"type": "arm"}, timeout=10))
    time.sleep(1)
    s1 = c.status()["loop"]
    t = time.perf_counter()
    r = c.command({"type": "shaper", "name": "robust", "omega_band_percent": 50, "vibration_percent": 0.1, "zeta_band": [0.01, 10]}, timeout=60)
    print(f"{time.perf_counter()-t:.2f} s", {k: r.get(k) for k in ("ok", "error")})
    time.sleep(0.5)
    st = c.status()
    s2 = st["loop"]
    print(st["state"], st.get("fault"), "late", s2["late_blocks"] - s1["late_blocks"], "lost", s2["lost_samples"] - s1["lost_samples"], s2["lateness_us"])
    c.close()
