"""The HTTP side: routes, the read-only handler, and `serve` (the standard library's http.server).

Safe by default: binds 127.0.0.1 (and then answers only requests addressed to a loopback
name, so a web page that rebinds its DNS name to 127.0.0.1 cannot read the data), answers GET
and HEAD only, and never turns a URL into a file path. Every name in a URL is looked up in a table built at start-up (scenario ids from the shard
summaries, channel names from the raster's channel table, static assets listed from the
package), so `..`, absolute paths and encoded slashes match nothing and get a 404. Errors are
one-line pages; tracebacks go to the server's log, never to the browser.
"""

from __future__ import annotations

import importlib.resources
import json
import sys
import threading
import traceback
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from kraken.errors import ShardError, UserError
from kraken.inspect.output import Output
from kraken.inspect.reports import ls_report
from kraken.inspect.serve import pages
from kraken.inspect.serve.catalog import Catalog, TableQuery
from kraken.inspect.serve.scenes import LAYER_ORDER, SceneSource, load_prediction_file, raw_files

__all__ = ["App", "NotFound", "make_server", "serve", "STATIC_TYPES"]

STATIC_TYPES = {".css": "text/css; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".png": "image/png"}
_KNOWN_MANIFEST_KEYS = {
    "code_version",
    "config",
    "config_hash",
    "contract_version",
    "files",
    "formats",
    "inputs",
    "kraken_manifest_version",
    "scenes_per_shard",
    "shards",
    "split",
    "totals",
}


class NotFound(KeyError):
    """An id, name or path the app does not have; its message goes on the 404 page."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "not found"


def _static_assets() -> dict[str, bytes]:
    """name -> bytes of every file in the package's static/ folder (package data)."""
    root = importlib.resources.files("kraken.inspect.serve") / "static"
    out = {}
    for entry in root.iterdir():
        if entry.is_file() and any(entry.name.endswith(ext) for ext in STATIC_TYPES):
            out[entry.name] = entry.read_bytes()
    return out


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON: {type(value).__name__}")


class App:
    """The pages and data of one output, by route; independent of the socket.

    Args:
      output: the pipeline output folder.
      predictions: prediction files (.ktb) to overlay, one or two.
      raw: globs of the raw TFRecords the output was made from (for the time slider).
      count_in_background: start counting agents per scene at once (the CLI does; tests may not).

    Raises:
      ValueError: OUTPUT is not a finished output, a prediction file is unreadable, or a --raw
        glob matches nothing.
    """

    def __init__(self, output: str, predictions=(), raw=(), count_in_background: bool = True):
        self.out = Output(output)
        if len(predictions) > 2:
            raise UserError(f"--predictions should name one or two files (model and baseline), got {len(predictions)}")
        files = []
        for path in predictions:
            try:
                files.append(load_prediction_file(path))
            except OSError as err:
                raise UserError(f"--predictions {path}: cannot be read ({err.strerror or err})") from None
        self.catalog = Catalog(self.out)
        self.scenes = SceneSource(self.out, self._shard_of, files, raw_files(list(raw)) if raw else {})
        self.static = _static_assets()
        self._ls = None
        self._ls_lock = threading.Lock()
        if count_in_background:
            self.catalog.start_counting()

    def _shard_of(self, scenario_id: str) -> str:
        row = self.catalog.by_id.get(scenario_id)
        if row is None:
            raise NotFound(f"no scene {scenario_id!r} in {self.out.path} ({len(self.catalog.rows)} scenes)")
        return row.shard

    def ls(self) -> dict:
        # Shard presence and sizes are checked once (a Zarr store is walked, not hashed).
        with self._ls_lock:
            if self._ls is None:
                report = ls_report(self.out)
                report["manifest_extra"] = {k: v for k, v in self.out.manifest.items() if k not in _KNOWN_MANIFEST_KEYS}
                report["manifest_extra"]["totals"] = self.out.manifest.get("totals", {})
                self._ls = report
            return self._ls

    # Each handler returns (status, content type, body bytes).

    def handle(self, raw_path: str):
        parsed = urllib.parse.urlsplit(raw_path)
        # Split before unquoting: an encoded slash stays inside its segment and names nothing.
        segments = [urllib.parse.unquote(s) for s in parsed.path.split("/")[1:]]
        params = {k: v[-1] for k, v in urllib.parse.parse_qs(parsed.query, keep_blank_values=True).items()}
        if any(s in ("..", ".") or "/" in s or "\\" in s or "\0" in s for s in segments):
            raise NotFound(f"no such page: {parsed.path}")
        match segments:
            case [""] | []:
                return self.index(params)
            case ["scene", sid]:
                self.scenes.sample(self._known(sid))  # a damaged shard gets its error page here already
                labels = [f.label for f in self.scenes.predictions]
                return 200, "text/html; charset=utf-8", pages.scene_page(sid, self._shard_of(sid), labels).encode()
            case ["api", "scene", name] if name.endswith(".json"):
                return self._json(self.scenes.scene(self._known(name[:-5])))
            case ["api", "raw", name] if name.endswith(".json"):
                sid = self._known(name[:-5])
                try:
                    return self._json(self.scenes.raw_steps(sid))
                except KeyError as err:
                    raise NotFound(err.args[0]) from None
            case ["layer", sid, name] if name.endswith(".png"):
                channel = name[:-4]
                if channel not in LAYER_ORDER:
                    raise NotFound(f"no raster channel {channel!r}; channels: {', '.join(LAYER_ORDER)}")
                return 200, "image/png", self.scenes.layer_png(self._known(sid), channel)
            case ["dead-letters"]:
                body = pages.dead_letters_page(
                    self.out.iter_dead_letters(), (self.out.manifest.get("totals") or {}).get("errors_by_kind", {})
                )
                return 200, "text/html; charset=utf-8", body.encode()
            case ["stats"]:
                return 200, "text/html; charset=utf-8", self.stats().encode()
            case ["static", name] if name in self.static:
                ext = name[name.rfind(".") :]
                return 200, STATIC_TYPES[ext], self.static[name]
            case ["favicon.ico"]:
                return 204, "image/x-icon", b""
        raise NotFound(f"no such page: {parsed.path}")

    def _known(self, sid: str) -> str:
        self._shard_of(sid)
        return sid

    @staticmethod
    def _json(data) -> tuple:
        return 200, "application/json", json.dumps(data, default=_json_default, separators=(",", ":")).encode()

    def index(self, params: dict) -> tuple:
        query = TableQuery.from_params(params)
        table = self.catalog.table(query)
        body = pages.index_page(self.ls(), table, query, params, self.catalog)
        return 200, "text/html; charset=utf-8", body.encode()

    def stats(self) -> str:
        stats = self.out.read_json("stats.json", {}) or {}
        rows = [r for r in self.catalog.rows if r.counts is not None]
        per_scene = {}
        for name in ("agents", "predict", "interest"):
            values = [r.counts[name] for r in rows]
            if not values:
                continue
            top = max(values)
            width = max(1, -(-(top + 1) // 20))  # at most 20 bins
            hist = {}
            for lo in range(0, top + 1, width):
                label = str(lo) if width == 1 else f"{lo}-{lo + width - 1}"
                hist[label] = sum(lo <= v < lo + width for v in values)
            per_scene[name] = hist
        counted = f"{len(rows)} of {len(self.catalog.rows)} scenes counted"
        return pages.stats_page(stats, per_scene, counted)


class _Handler(BaseHTTPRequestHandler):
    app: App  # set on the subclass make_server builds
    server_version = "kraken-inspect"
    sys_version = ""

    def do_GET(self):
        self._answer(send_body=True)

    def do_HEAD(self):
        self._answer(send_body=False)

    def _not_allowed(self):
        self._send(
            405,
            "text/html; charset=utf-8",
            pages.error_page(405, "read-only: only GET and HEAD are answered").encode(),
            True,
            {"Allow": "GET, HEAD"},
        )

    do_POST = do_PUT = do_DELETE = do_PATCH = _not_allowed

    def _answer(self, send_body: bool):
        allowed = getattr(self.server, "allowed_hosts", None)
        host = (self.headers.get("Host") or "").lower()
        if allowed is not None and host not in allowed:
            # A page elsewhere that rebinds its DNS name to this machine is sent away.
            body = pages.error_page(
                403, f"unexpected Host header {host!r}: open the app as {sorted(allowed)[0]}"
            ).encode()
            self._send(403, "text/html; charset=utf-8", body, send_body)
            return
        try:
            status, ctype, body = self.app.handle(self.path)
        except NotFound as err:
            status, ctype, body = 404, "text/html; charset=utf-8", pages.error_page(404, str(err)).encode()
        except ShardError as err:
            status, ctype, body = 500, "text/html; charset=utf-8", pages.error_page(500, str(err)).encode()
        except Exception as err:  # any other failure: one line for the browser, the traceback for the log
            traceback.print_exc(file=sys.stderr)
            status, ctype = 500, "text/html; charset=utf-8"
            body = pages.error_page(500, f"{type(err).__name__}: {err}").encode()
        self._send(status, ctype, body, send_body)

    def _send(self, status, ctype, body, send_body, headers=None):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        # Everything is served by the app: the browser may load nothing from elsewhere.
        self.send_header(
            "Content-Security-Policy", "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'"
        )
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if send_body:
            self.wfile.write(body)

    def log_message(self, fmt, *args):
        if getattr(self.server, "quiet", False):
            return
        sys.stderr.write(f"{self.address_string()} {fmt % args}\n")


def make_server(app: App, host: str = "127.0.0.1", port: int = 8000, quiet: bool = False) -> ThreadingHTTPServer:
    """An HTTP server for `app` (port 0: any free port; read it from server.server_address)."""
    handler = type("Handler", (_Handler,), {"app": app})
    server = ThreadingHTTPServer((host, port), handler)
    server.daemon_threads = True
    server.quiet = quiet
    bound = server.server_address[1]
    # On a loopback address only the loopback names are answered (DNS rebinding); an address
    # the user chose to expose (--host 0.0.0.0, a LAN address) answers any name.
    if host in ("127.0.0.1", "localhost", "::1"):
        server.allowed_hosts = {f"127.0.0.1:{bound}", f"localhost:{bound}", f"[::1]:{bound}"}
    else:
        server.allowed_hosts = None
    return server


def serve(app: App, host: str = "127.0.0.1", port: int = 8000) -> None:
    server = make_server(app, host, port)
    h, p = server.server_address[:2]
    print(
        f"kraken inspect serve: {app.out.path} ({len(app.catalog.rows)} scenes) at http://{h}:{p}/ (Ctrl-C stops)",
        flush=True,
    )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
