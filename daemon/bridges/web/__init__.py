"""``mocapd web``: the browser display, a process beside the daemon (docs/web.md).

It subscribes to the daemon's publishing socket through the client library (:mod:`.relay`, in a thread of its own)
and serves one page and a WebSocket with aiohttp (:mod:`.server`). Each browser is sent the wire protocol's JSON
objects as the daemon published them: the ``description`` when it connects and when it changes, the latest
``pose`` and ``markers`` at the display's rate (latest wins: a browser that falls behind loses frames here, never at
the daemon), every ``status`` and ``calibration``. A browser may send control requests (the protocol's request
JSON, :mod:`.commands`), which need the display's operator token and are relayed to the daemon's control socket.
"""
