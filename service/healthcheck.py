"""`python -m service.healthcheck`: exit 0 when the local service's /readyz answers 200, else 1.

The Docker HEALTHCHECK (python:3.11-slim has no curl). Reads the port and host from the same `MRM_*`
environment as the server; a wildcard bind address is probed on the loopback interface.
"""

from __future__ import annotations

import sys
import urllib.error
import urllib.request
from collections.abc import Sequence

from service.settings import Settings

_WILDCARDS = ("", "0.0.0.0", "::")
TIMEOUT_S = 4.0


def readyz_url(settings: Settings) -> str:
    host = "127.0.0.1" if settings.host in _WILDCARDS else settings.host
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{settings.port}/readyz"


def main(argv: Sequence[str] | None = None) -> int:
    """Probe /readyz once; the reason for a failure goes to stderr."""
    url = readyz_url(Settings())
    try:
        with urllib.request.urlopen(url, timeout=TIMEOUT_S) as response:
            return 0 if response.status == 200 else 1
    except urllib.error.HTTPError as exc:
        sys.stderr.write(f"{url}: {exc.code} {exc.read().decode('utf-8', 'replace')}\n")
    except (urllib.error.URLError, OSError) as exc:
        sys.stderr.write(f"{url}: {exc}\n")
    return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
