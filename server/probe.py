"""The container healthcheck: is this machine's server ready? (`python -m server.probe`, exit 0 when it is).

One probe for the Dockerfile's HEALTHCHECK and compose's, so both follow the server's own settings: its port
(CLASP_PORT) and its scheme, https once CLASP_SSL_CERTFILE is set. It asks the loopback address, for which the
server's certificate is not issued, so over TLS it checks readiness and not the certificate; clients do that.
Standard library only: it runs every few seconds and must not import torch.
"""

from __future__ import annotations

import os
import ssl
import sys
import urllib.request


def ready(timeout: float = 4.0) -> bool:
    """GET /readyz on loopback answered 200."""
    tls = bool(os.environ.get("CLASP_SSL_CERTFILE", "").strip())
    url = f"{'https' if tls else 'http'}://127.0.0.1:{os.environ.get('CLASP_PORT', '8000')}/readyz"
    context = None
    if tls:  # loopback: the certificate names the host clients use, not 127.0.0.1 (see above)
        context = ssl.create_default_context()
        context.check_hostname = False
        context.verify_mode = ssl.CERT_NONE
    # no proxy: the environment's http_proxy (Docker passes the host's on) would take loopback elsewhere
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}), urllib.request.HTTPSHandler(context=context))
    try:
        with opener.open(url, timeout=timeout) as response:
            return response.status == 200
    except OSError:  # refused, timed out, TLS failed, or an HTTP error status (HTTPError is an OSError)
        return False


if __name__ == "__main__":
    sys.exit(0 if ready() else 1)
