"""``splinegon watch --http``: a live map of every vehicle on the zenoh network, in a browser.

- :mod:`service.web.hub`     what the page is told: the latest sample of each
  key, each vehicle's recent track and events, the frame; pure Python, no I/O.
- :mod:`service.web.server`  the zenoh session (its callbacks hand samples to the
  asyncio loop) and the aiohttp server: the page, its assets and a websocket.
- ``static/``                the page: plain HTML, SVG and JavaScript, shipped in
  the package (no CDN, no build step).
"""
