"""The annotator's web server: stdlib `http.server`, bound to 127.0.0.1 unless told otherwise.

Routes (everything else is 404; nothing maps a URL onto a file path):

    GET  /                                   the page (web/index.html)
    GET  /static/<name>                      one of the packaged assets in web/ (a fixed list)
    GET  /favicon.ico                        204 (none)
    GET  /api/episodes                       [{episode, state, proposal, labels}]
    GET  /api/episodes/<ep>                  the episode: frames, fps, size, labels, proposal, overlay layout
    GET  /api/episodes/<ep>/overlay.bin      int16 pixels: hand joints (T, J, 2), then object points (T, K, N, 2)
    GET  /api/episodes/<ep>/frames/<i>.jpg   one frame of the left view, decoded from the store's video
    POST /api/episodes/<ep>/labels           {"intervals": {finger: [[start, stop)]]} -> a new manual artifact

Episode names in URLs are percent-encoded and looked up among the store's proposals. Requests whose
`Host` is not this server's (DNS rebinding) get 403. A POST must be JSON, carry the page's per-server
token in `X-Dppipe-Token` (the page has it in a meta tag; another site cannot read it), and come from
this origin where the browser says (`Origin`, `Sec-Fetch-Site`). Every error response closes the
connection, so a body the server did not read is never parsed as a next request; bodies are at most
MAX_BODY bytes and JSON_MAX_DEPTH deep; a client that stalls for TIMEOUT_S is dropped.
"""

from __future__ import annotations

import hmac
import json
import re
import secrets
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Callable, Mapping
from urllib.parse import unquote, urlsplit

from dppipe.annotate.data import Annotator
from dppipe.errors import DppipeError

ASSETS = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8", "style.css": "text/css; charset=utf-8"}
MAX_BODY = 1 << 20
JSON_MAX_DEPTH = 16  # labels are {"intervals": {finger: [[start, stop], ...]}}: depth 4
TIMEOUT_S = 10.0  # seconds a client may take to send a request (line, headers, body)
TOKEN_HEADER = "X-Dppipe-Token"
EPISODES_CACHED = 8  # descriptions and overlays kept in memory (a 10 s episode's overlay is ~0.3 MB)

_EP = r"/api/episodes/(?P<ep>[^/]+)"
ROUTES_GET = [
    (re.compile(r"/api/episodes/?"), "episodes"),
    (re.compile(_EP + r"/?"), "episode"),
    (re.compile(_EP + r"/overlay\.bin"), "overlay"),
    (re.compile(_EP + r"/frames/(?P<i>\d{1,7})\.jpg"), "frame"),
]
ROUTES_POST = [(re.compile(_EP + r"/labels"), "save")]


def _load_assets() -> dict[str, bytes]:
    web = resources.files("dppipe.annotate") / "web"
    return {name: (web / name).read_bytes() for name in ASSETS}


class AnnotatorServer(ThreadingHTTPServer):
    """A threading HTTP server around one `Annotator`. `url` is where it listens."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, annotator: Annotator, host: str = "127.0.0.1", port: int = 0, log: Callable[[str], None] | None = None):
        import av  # noqa: F401  (imported now, not on the first episode's clock)
        import cv2  # noqa: F401

        self.annotator = annotator
        self.token = secrets.token_urlsafe(24)  # the page carries it; every write must send it back
        self.assets = _load_assets()
        self.assets["index.html"] = self.assets["index.html"].replace(
            b"<head>\n", b'<head>\n<meta name="dppipe-token" content="' + self.token.encode() + b'">\n', 1)
        self.log = log
        super().__init__((host, port), Handler)
        self.host = host
        self.port = int(self.server_address[1])
        shown = "127.0.0.1" if host in ("", "0.0.0.0") else host
        self.url = f"http://{shown}:{self.port}/"
        loopback = host in ("127.0.0.1", "localhost", "::1")
        self.allowed_hosts = (
            {f"127.0.0.1:{self.port}", f"localhost:{self.port}", f"[::1]:{self.port}"} if loopback else None
        )
        self._episode_cache: dict[str, tuple[dict, bytes]] = {}
        self._cache_lock = threading.Lock()
        self._prefetching: set[str] = set()
        self._episode_locks: dict[str, threading.Lock] = {}

    def episode(self, ep: str, prefetch_next: bool = True) -> tuple[dict, bytes]:
        """The episode's description and overlay, computed once per shown label set."""
        entry = self.annotator.entry(ep)
        token = f"{ep}\0{entry.labels_key}"
        with self._cache_lock:
            ep_lock = self._episode_locks.setdefault(ep, threading.Lock())
        with ep_lock:  # the description and the overlay are asked for at once: compute them once
            with self._cache_lock:
                hit = self._episode_cache.get(token)
            if hit is None:
                hit = self.annotator.load(ep)
                with self._cache_lock:
                    kept = [(k, v) for k, v in self._episode_cache.items() if not k.startswith(ep + "\0")]
                    self._episode_cache = dict(kept[-(EPISODES_CACHED - 1) :])  # the most recent few
                    self._episode_cache[token] = hit
        desc = dict(hit[0])
        desc["next"] = self.annotator.next_episode(ep)
        if prefetch_next and desc["next"] and desc["next"] != ep:
            self._prefetch(desc["next"])
        return desc, hit[1]

    def _prefetch(self, ep: str) -> None:
        """Load the next episode in the background, so 'accept and next' shows it at once."""
        with self._cache_lock:
            if ep in self._prefetching or any(k.startswith(ep + "\0") for k in self._episode_cache):
                return
            self._prefetching.add(ep)

        def work():
            try:
                self.episode_quiet(ep)
            finally:
                with self._cache_lock:
                    self._prefetching.discard(ep)

        threading.Thread(target=work, daemon=True).start()

    def episode_quiet(self, ep: str) -> None:
        try:
            self.episode(ep, prefetch_next=False)
        except DppipeError:
            pass


class Handler(BaseHTTPRequestHandler):
    server: AnnotatorServer
    protocol_version = "HTTP/1.1"
    disable_nagle_algorithm = True  # headers and body go out at once, no 40 ms delayed-ACK stalls
    timeout = TIMEOUT_S  # the socket's: a client that stalls mid-request is dropped
    server_version = "dppipe-annotate"
    sys_version = ""

    # --- plumbing ----------------------------------------------------------------------------------
    def log_message(self, fmt: str, *args: Any) -> None:
        if self.server.log is not None:
            self.server.log(fmt % args)

    def _send(self, status: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        if status != HTTPStatus.NO_CONTENT:
            self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", "default-src 'self'; frame-ancestors 'none'")
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj: Any, status: int = 200) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        # close after every error: whatever of the request was not read (a body sent with a refused
        # request) must never be read as the next request on this connection
        self.close_connection = True
        self._json({"error": message}, status)

    def _same_origin(self) -> bool:
        """The browser's own word on where a request comes from, where it gives one."""
        origin = self.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc != (self.headers.get("Host") or ""):
            return False
        site = self.headers.get("Sec-Fetch-Site")
        return site is None or site in ("same-origin", "none")

    def _route(self, table) -> tuple[str, dict[str, str]] | None:
        path = urlsplit(self.path).path
        for rx, name in table:
            m = rx.fullmatch(path)
            if m:
                return name, {k: unquote(v) for k, v in m.groupdict().items()}
        return None

    def _host_ok(self) -> bool:
        allowed = self.server.allowed_hosts
        return allowed is None or (self.headers.get("Host") or "") in allowed

    def __getattr__(self, name: str):
        # any other method (PUT, DELETE, or one made up) is refused with 405, not the stdlib's 501
        if name.startswith("do_"):
            return lambda: self._error(HTTPStatus.METHOD_NOT_ALLOWED, "only GET and POST")
        raise AttributeError(name)

    # --- GET ---------------------------------------------------------------------------------------
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self._host_ok():
            return self._error(HTTPStatus.FORBIDDEN, "unexpected Host header")
        path = urlsplit(self.path).path
        if path == "/":
            return self._send(200, self.server.assets["index.html"], ASSETS["index.html"])
        if path == "/favicon.ico":
            return self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon", cache=True)
        if path.startswith("/static/"):
            name = path[len("/static/") :]
            if name in self.server.assets:
                return self._send(200, self.server.assets[name], ASSETS[name])
            return self._error(HTTPStatus.NOT_FOUND, "no such asset")
        hit = self._route(ROUTES_GET)
        if hit is None:
            return self._error(HTTPStatus.NOT_FOUND, "no such route")
        name, args = hit
        try:
            if name == "episodes":
                return self._json({"episodes": self.server.annotator.episodes()})
            ep = args["ep"]
            if ep not in {e["episode"] for e in self.server.annotator.episodes()}:
                return self._error(HTTPStatus.NOT_FOUND, f"no episode '{ep}'")
            if name == "episode":
                return self._json(self.server.episode(ep)[0])
            if name == "overlay":
                return self._send(200, self.server.episode(ep)[1], "application/octet-stream")
            if name == "frame":
                jpg = self.server.annotator.frame(ep, int(args["i"]))
                if jpg is None:
                    return self._error(HTTPStatus.NOT_FOUND, f"episode '{ep}' has no decodable frame {args['i']}")
                return self._send(200, jpg, "image/jpeg", cache=True)
        except DppipeError as exc:
            return self._error(HTTPStatus.UNPROCESSABLE_ENTITY, str(exc))
        return self._error(HTTPStatus.NOT_FOUND, "no such route")

    # --- POST --------------------------------------------------------------------------------------
    def do_POST(self) -> None:
        if not self._host_ok():
            return self._error(HTTPStatus.FORBIDDEN, "unexpected Host header")
        hit = self._route(ROUTES_POST)
        if hit is None:
            return self._error(HTTPStatus.NOT_FOUND, "no such route")
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            return self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send labels as application/json")
        if not self._same_origin():
            return self._error(HTTPStatus.FORBIDDEN, "cross-site request")
        if not hmac.compare_digest((self.headers.get(TOKEN_HEADER) or "").encode(), self.server.token.encode()):
            return self._error(HTTPStatus.FORBIDDEN, f"missing or wrong {TOKEN_HEADER} (reload the page)")
        try:
            n = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            n = -1
        if not 0 < n <= MAX_BODY:
            return self._error(HTTPStatus.BAD_REQUEST, f"body must be 1..{MAX_BODY} bytes of JSON")
        raw = self.rfile.read(n)
        if len(raw) < n:
            return self._error(HTTPStatus.BAD_REQUEST, f"body ended after {len(raw)} of {n} bytes")
        if _json_depth(raw) > JSON_MAX_DEPTH:
            return self._error(HTTPStatus.BAD_REQUEST, f"JSON nested deeper than {JSON_MAX_DEPTH}")
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            return self._error(HTTPStatus.BAD_REQUEST, "body is not valid JSON")
        ep = hit[1]["ep"]
        if ep not in {e["episode"] for e in self.server.annotator.episodes()}:
            return self._error(HTTPStatus.NOT_FOUND, f"no episode '{ep}'")
        if not isinstance(body, dict) or not isinstance(body.get("intervals"), dict):
            return self._error(HTTPStatus.BAD_REQUEST, 'expected {"intervals": {finger: [[start, stop], ...]}}')
        try:
            key = self.server.annotator.save(ep, body["intervals"])
        except DppipeError as exc:
            return self._error(HTTPStatus.UNPROCESSABLE_ENTITY, str(exc))
        entry = self.server.annotator.entry(ep)
        return self._json({"key": key, "state": entry.state, "next": self.server.annotator.next_episode(ep)})


def _json_depth(raw: bytes) -> int:
    """The deepest bracket nesting of a JSON text (outside strings), without parsing it."""
    depth = deepest = 0
    in_str = esc = False
    for b in raw:
        if in_str:
            if esc:
                esc = False
            elif b == 0x5C:  # backslash
                esc = True
            elif b == 0x22:  # quote
                in_str = False
        elif b == 0x22:
            in_str = True
        elif b in (0x5B, 0x7B):  # [ {
            depth += 1
            deepest = max(deepest, depth)
        elif b in (0x5D, 0x7D):
            depth -= 1
    return deepest


def make_server(
    store,
    proposals: Mapping[str, str] | None = None,
    host: str = "127.0.0.1",
    port: int = 0,
    log: Callable[[str], None] | None = None,
) -> AnnotatorServer:
    """A server over `store` (not yet serving; call `serve_forever()`, e.g. in a thread). Port 0 picks a
    free one. `proposals`: episode -> auto contact key; None = every proposal in the store."""
    return AnnotatorServer(Annotator(store, proposals), host=host, port=port, log=log)


def serve(
    store,
    proposals: Mapping[str, str] | None = None,
    host: str = "127.0.0.1",
    port: int = 8765,
    open_browser: bool = False,
    quiet: bool = True,
) -> None:
    """Serve the annotator until Ctrl-C. Prints its URL on stdout; request logs (unless quiet) on stderr."""
    log = None if quiet else (lambda line: print(line, file=sys.stderr))
    srv = make_server(store, host=host, port=port, proposals=proposals, log=log)
    eps = srv.annotator.episodes()
    first = next((e["episode"] for e in eps if e["state"] == "proposed"), eps[0]["episode"] if eps else None)
    if first is not None:
        srv._prefetch(first)  # read, project and start decoding it while the user opens the page
    n = len(eps)
    print(srv.url, flush=True)
    print(f"annotating {n} episode(s) from {store.url}; Ctrl-C to stop", file=sys.stderr, flush=True)
    if open_browser:
        import webbrowser

        webbrowser.open(srv.url)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.server_close()
