"""Programs the benchmark runs as child processes, by path (``python child_x.py ARGS``).

Run by path, not with ``-m``, so that a child imports only what it measures (not this
package or :mod:`piezo_hil.bench`): ``child_analyze.py`` reports the import time and peak
memory of the analysis, ``child_ping.py`` and ``child_token.py`` are the bare Zenoh
baselines of the latency and startup parts.
"""
