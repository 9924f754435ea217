"""``piezo-hil web``: the lab console in the browser (live scope, controls, status, several rigs).

A separate process that joins Zenoh as a client (like ``piezo-hil send``) and serves one page
over aiohttp with a WebSocket; the daemon's loop never waits for it. Modules: :mod:`.decimate`
(the min/max envelope per pixel column, numpy only), :mod:`.ring` (the last seconds of
telemetry), :mod:`.link` (one rig's Zenoh session), :mod:`.scope` (the binary frames and the
step report), :mod:`.page` (one page's WebSocket), :mod:`.access` (origin check, logins),
:mod:`.server` (the routes); the page itself is ``static/`` (uPlot shipped with its license).
Documented in ``docs/console.md``.
"""

from piezo_hil.apps.web.decimate import envelope, samples_per_column

__all__ = ["envelope", "samples_per_column"]
