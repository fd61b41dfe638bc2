"""The read-only HTTP endpoints of ``--metrics`` and ``--status``: stdlib ``http.server`` in a daemon thread.

``--status`` bound to anything but loopback needs a token (``--status-token`` or ``EXTODS_STATUS_TOKEN``):
every request then carries it (``?token=...`` or ``Authorization: Bearer ...``), else 403. The page has no
external assets (inline CSS and JS): it works on an air-gapped network.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import socket
import threading
import urllib.parse
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any

from extods.errors import ExtodsError

TOKEN_ENV = "EXTODS_STATUS_TOKEN"
FIGURE_TYPES = {".png": "image/png", ".svg": "image/svg+xml"}


class EndpointError(ExtodsError):
    """A bad --metrics / --status address or a refused bind (one line)."""


def parse_endpoint(flag: str, text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6; a bare ``PORT`` means 127.0.0.1); port 0 takes any free one."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise EndpointError(f"{flag} {text}: expected HOST:PORT") from None
    if not 0 <= number <= 65535:
        raise EndpointError(f"{flag} {text}: port outside 0..65535")
    return host, number


def is_loopback(host: str) -> bool:
    """``host`` names only this machine (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, address: tuple[str, int], handler: type[BaseHTTPRequestHandler]) -> None:
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, handler)


class Endpoint:
    """One HTTP server in a daemon thread; ``routes`` maps a path to a function returning (status, type, body)."""

    def __init__(self, host: str, port: int, routes: Callable[[str, dict[str, list[str]]], tuple[int, str, bytes]],
                 *, token: str | None = None) -> None:
        self.token = token

        endpoint = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                url = urllib.parse.urlsplit(self.path)
                query = urllib.parse.parse_qs(url.query)
                if not endpoint.authorised(query, self.headers.get("Authorization", "")):
                    status, ctype, body = 403, "text/plain", b"403: a token is needed (?token=...)\n"
                else:
                    try:
                        status, ctype, body = routes(url.path, query)
                    except Exception as exc:  # a bug in a page must not end the run
                        status, ctype, body = 500, "text/plain", f"500: {type(exc).__name__}\n".encode()
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:  # quiet: no line per scrape
                return

        try:
            self.server = _Server((host, port), Handler)
        except OSError as exc:
            raise EndpointError(f"cannot listen on tcp {host}:{port}: {exc.strerror or exc}") from None
        self.address = self.server.server_address[:2]
        self.thread = threading.Thread(target=self.server.serve_forever, name=f"extods-http-{self.address[1]}",
                                       daemon=True)
        self.thread.start()

    def authorised(self, query: dict[str, list[str]], authorization: str) -> bool:
        if self.token is None:
            return True
        given = (query.get("token") or [""])[0] or authorization.removeprefix("Bearer ").strip()
        return hmac.compare_digest(given.encode(), self.token.encode())

    def url(self, path: str = "/") -> str:
        host, port = self.address
        return f"http://{f'[{host}]' if ':' in host else host}:{port}{path}"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def metrics_endpoint(host: str, port: int, registry: Any) -> Endpoint:
    """``/metrics`` (and ``/``): the registry in Prometheus's text format."""
    from extods.observe.metrics import exposition

    def routes(path: str, query: dict[str, list[str]]) -> tuple[int, str, bytes]:
        if path in ("/", "/metrics"):
            body, ctype = exposition(registry)
            return 200, ctype, body
        return 404, "text/plain", b"404\n"

    return Endpoint(host, port, routes)


def page_html(snapshot: dict[str, Any]) -> bytes:
    """The status page with the current snapshot inline (it renders at once, then polls status.json)."""
    template = resources.files("extods.observe").joinpath("status.html").read_text(encoding="utf-8")
    data = json.dumps(snapshot, allow_nan=False, default=str).replace("</", "<\\/")
    return template.replace("/*INITIAL*/null", data).encode()


def status_endpoint(host: str, port: int, snapshot: Callable[[], dict[str, Any]], *, token: str | None,
                    files: Path | None = None) -> Endpoint:
    """``/`` the page, ``/status.json`` the snapshot, ``/figures/NAME`` a figure the snapshot lists."""
    if token is None and not is_loopback(host):
        raise EndpointError(f"--status {host}:{port}: not loopback, so it needs a token "
                            f"(--status-token TOKEN or {TOKEN_ENV})")

    def routes(path: str, query: dict[str, list[str]]) -> tuple[int, str, bytes]:
        snap = _json_safe(snapshot())
        if path == "/":
            return 200, "text/html; charset=utf-8", page_html(snap)
        if path == "/status.json":
            return 200, "application/json", json.dumps(snap, allow_nan=False, default=str).encode()
        name = urllib.parse.unquote(path.removeprefix("/figures/"))
        if path.startswith("/figures/") and files is not None and name in snap.get("figures", []):
            return 200, FIGURE_TYPES[Path(name).suffix], (files / name).read_bytes()
        return 404, "text/plain", b"404\n"

    return Endpoint(host, port, routes, token=token)


def _json_safe(value: Any) -> Any:
    """NaN and infinities as null (JSON has none)."""
    if isinstance(value, float):
        return value if value == value and value not in (float("inf"), float("-inf")) else None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value
