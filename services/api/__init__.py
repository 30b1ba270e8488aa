"""The REST API (``gmd serve``): jobs, their progress as Server-Sent Events, their shards for
download, the served evaluator, labelling and the web pages. Mounted under ``/v1``;
``/healthz`` and ``/metrics`` (Prometheus) at the root.

Mutating calls need ``Authorization: Bearer <token>`` (``GMD_API__TOKEN``) unless the
server runs in dev mode. Errors are JSON with a message, never a traceback. The job store
is the queue: the API writes jobs, a coordinator runs them.

Layout (as the FastAPI full-stack template): ``main`` (``create_app``), ``models`` (every
request, response and error model), ``deps`` (settings, store, token), ``routes/`` (one
router per domain), and the request guard, rate limiter and upload unpacking beside them.
"""
