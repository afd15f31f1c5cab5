"""Interactive heatmap viewer in the browser (the live tool of Dense Object Nets).

``cyclecorr view --model M IMAGES...`` serves a page on 127.0.0.1 only. A click on a pixel of one
image shows, on every other image, the matching distribution of that pixel's descriptor as a
heatmap, the best match (nearest neighbour) and the spatial expectation with its variance.

Each image is described once when the server starts; a click costs one similarity map per image.

Routes: ``/`` the page; ``/image/<i>.png`` image i; ``/match?src=i&x=X&y=Y`` JSON with, per
other image, ``best`` (x, y), ``mean`` (x, y), ``variance`` (px^2), ``score`` and ``heatmap``
(a data-URL PNG, RGBA, the size of that image).
"""

from __future__ import annotations

import base64
import errno
import io
import json
import re
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlparse

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from cyclecorr.api import DescriptorModel
from cyclecorr.models import upsample_descriptors
from cyclecorr.ops.correspondence import argmax_match, match_distribution, sample_descriptors

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>cyclecorr viewer</title>
<style>
body { font-family: sans-serif; margin: 12px; background: #222; color: #eee; }
#grid { display: flex; flex-wrap: wrap; gap: 12px; }
.cell { position: relative; }
.cell img { display: block; max-width: 480px; }
.cell img.heat { position: absolute; left: 0; top: 0; pointer-events: none; opacity: 0.6; }
.mark { position: absolute; width: 10px; height: 10px; margin: -7px 0 0 -7px; border: 2px solid; border-radius: 50%; pointer-events: none; }
.caption { font-size: 12px; }
</style></head>
<body><div id="status">click a pixel of any image</div><div id="grid"></div>
<script>
const N = __COUNT__;
const grid = document.getElementById('grid');
for (let i = 0; i < N; i++) {
  const cell = document.createElement('div'); cell.className = 'cell'; cell.id = 'cell' + i;
  const img = document.createElement('img'); img.src = '/image/' + i + '.png'; img.id = 'img' + i;
  img.addEventListener('click', ev => query(i, ev));
  const cap = document.createElement('div'); cap.className = 'caption'; cap.id = 'cap' + i; cap.textContent = 'image ' + i;
  cell.appendChild(img); cell.appendChild(cap); grid.appendChild(cell);
}
function clear() { document.querySelectorAll('.heat, .mark').forEach(e => e.remove()); }
function mark(i, x, y, color) {
  const img = document.getElementById('img' + i), s = img.clientWidth / img.naturalWidth;
  const m = document.createElement('div'); m.className = 'mark'; m.style.borderColor = color;
  m.style.left = (x + 0.5) * s + 'px'; m.style.top = (y + 0.5) * s + 'px';
  document.getElementById('cell' + i).appendChild(m);
}
async function query(i, ev) {
  const img = document.getElementById('img' + i), s = img.naturalWidth / img.clientWidth;
  const x = ev.offsetX * s - 0.5, y = ev.offsetY * s - 0.5;
  const r = await fetch(`/match?src=${i}&x=${x.toFixed(1)}&y=${y.toFixed(1)}`);
  const data = await r.json();
  clear(); mark(i, x, y, 'red');
  for (const t of data.targets) {
    const h = document.createElement('img'); h.className = 'heat'; h.src = t.heatmap;
    h.style.width = document.getElementById('img' + t.index).clientWidth + 'px';
    document.getElementById('cell' + t.index).appendChild(h);
    mark(t.index, t.best[0], t.best[1], 'lime');
    document.getElementById('cap' + t.index).textContent =
      `image ${t.index}: best (${t.best[0].toFixed(0)}, ${t.best[1].toFixed(0)}), score ${t.score.toFixed(2)}, variance ${t.variance.toFixed(0)} px²`;
  }
  document.getElementById('status').textContent = `query (${x.toFixed(0)}, ${y.toFixed(0)}) in image ${i}`;
  document.body.dataset.ready = '1';
}
</script></body></html>
"""


def _png_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


class ViewerState:
    """Images, their descriptors (computed once) and the click query."""

    def __init__(self, model: DescriptorModel, images: list[np.ndarray], temperature: float | None = None):
        if len(images) < 2:
            raise ValueError("the viewer needs at least two images")
        self.model, self.temperature = model, model.matching_temperature(temperature)  # None: the model's
        self.images = [np.asarray(img)[..., :3].astype(np.uint8) for img in images]
        self.coarse = [model.describe_coarse_with_size(img)[0] for img in self.images]
        self.full = [upsample_descriptors(c, img.shape[:2], model.stride) for c, img in zip(self.coarse, self.images)]
        self.pngs = [_png_bytes(img) for img in self.images]
        self.lock = threading.Lock()  # one model query at a time

    def match(self, src: int, x: float, y: float) -> dict[str, Any]:
        if not 0 <= src < len(self.images):
            raise ValueError(f"no image {src}")
        h, w = self.images[src].shape[:2]
        if not (-0.5 <= x <= w - 0.5 and -0.5 <= y <= h - 0.5):
            raise ValueError(f"point ({x}, {y}) is outside image {src} ({w}x{h})")
        point = torch.tensor([[[x, y]]], dtype=torch.float32, device=self.model.device)
        with self.lock, torch.no_grad():
            query = sample_descriptors(self.full[src], point, stride=1)
            targets = []
            for t in range(len(self.images)):
                if t == src:
                    continue
                best, score = argmax_match(query, self.full[t])
                dist = match_distribution(query, self.coarse[t], self.model.stride, self.temperature)
                th, tw = self.images[t].shape[:2]
                prob = F.interpolate(dist.prob, scale_factor=self.model.stride, mode="bilinear", align_corners=False)
                heat = prob[0, 0, :th, :tw].cpu().numpy()
                targets.append({
                    "index": t,
                    "best": best[0, 0].tolist(),
                    "score": float(score[0, 0]),
                    "mean": dist.mean[0, 0].tolist(),
                    "variance": float(dist.var[0, 0].sum()),
                    "heatmap": "data:image/png;base64," + base64.b64encode(_heat_png(heat)).decode(),
                })
        return {"source": src, "point": [x, y], "targets": targets}


def _heat_png(heat: np.ndarray) -> bytes:
    import matplotlib

    norm = heat / max(float(heat.max()), 1e-12)
    rgba = matplotlib.colormaps["jet"](norm)
    rgba[..., 3] = np.clip(norm * 1.5, 0, 1)  # transparent where the probability is low
    return _png_bytes((rgba * 255).astype(np.uint8))


# Host headers a local page sends; any other name (a DNS-rebinding attacker's domain that now
# resolves to 127.0.0.1) is refused, so other web pages cannot read the viewer's images.
_LOCAL_HOST = re.compile(r"^(localhost|127\.0\.0\.1|\[::1\])(:\d{1,5})?$", re.IGNORECASE)


def is_local_host_header(value: str | None) -> bool:
    """Whether a ``Host`` header names localhost, 127.0.0.1 or [::1] (with an optional port)."""
    return bool(value) and _LOCAL_HOST.match(value.strip()) is not None


def check_port(port: int, host: str = "127.0.0.1") -> None:
    """``ValueError`` for a port outside 0-65535 or one already in use on ``host``."""
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"port {port} is out of range: choose 1-65535, or 0 for any free port")
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as http.server does
        try:
            probe.bind((host, int(port)))
        except OSError as err:
            raise ValueError(_bind_message(err, host, port)) from None


def _bind_message(err: OSError, host: str, port: int) -> str:
    if err.errno == errno.EADDRINUSE:
        return f"port {port} on {host} is already in use: choose another --port, or 0 for any free port"
    if err.errno == errno.EACCES:
        return f"port {port} on {host} needs more privileges: choose a port above 1023, or 0 for any free port"
    return f"cannot serve on {host}:{port}: {err.strerror or err}"


class ViewerApp:
    """The viewer's routes over a :class:`ViewerState` (``/``, ``/image/<i>.png``, ``/match``).

    An app for :func:`make_server` is any object with ``respond(method, path, query, body) ->
    (status, body, content type)``; ``cyclecorr annotate`` serves its own app through the same server."""

    def __init__(self, state: ViewerState):
        self.state = state
        self.page = PAGE.replace("__COUNT__", str(len(state.images))).encode()

    def respond(self, method: str, path: str, query: dict[str, list[str]], body: bytes) -> tuple[int, bytes, str]:
        if method != "GET":
            return 405, b"method not allowed", "text/plain"
        if path == "/":
            return 200, self.page, "text/html; charset=utf-8"
        if path.startswith("/image/") and path.endswith(".png"):
            return image_response(self.state.pngs, path)
        if path == "/match":
            result = self.state.match(int(query_number(query, "src", int)), query_number(query, "x"),
                                      query_number(query, "y"))
            return 200, json.dumps(result).encode(), "application/json"
        return 404, b"not found", "text/plain"


def query_number(query: dict[str, list[str]], name: str, kind: type = float) -> float:
    """The finite number ``name`` of a request's query; a ``ValueError`` that names it otherwise
    (the server answers 400 with the message)."""
    import math

    values = query.get(name)
    if not values:
        raise ValueError(f"missing parameter {name!r} (a number)")
    try:
        value = kind(values[0])
    except ValueError:
        raise ValueError(f"parameter {name!r} must be {'an integer' if kind is int else 'a number'}, "
                         f"got {values[0][:40]!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"parameter {name!r} must be finite, got {values[0][:40]!r}")
    return value


def image_response(pngs: list[bytes], path: str) -> tuple[int, bytes, str]:
    """``/image/<i>.png`` from a list of PNG files: digits only (``-1`` would index from the end)."""
    index = path[len("/image/") : -len(".png")]
    if not index.isdigit() or int(index) >= len(pngs):
        return 404, b"no such image", "text/plain"
    return 200, pngs[int(index)], "image/png"


def is_local_origin(value: str | None) -> bool:
    """Whether an ``Origin`` header is absent or a page of localhost (any port)."""
    if value is None:
        return True
    url = urlparse(value.strip())
    return url.scheme in ("http", "https") and is_local_host_header(url.netloc)


def serve_until_interrupted(server: ThreadingHTTPServer) -> None:
    """Serve requests until Ctrl-C, then close the socket (``view`` and ``annotate``)."""
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def make_server(state: Any, port: int = 0, host: str = "127.0.0.1") -> ThreadingHTTPServer:
    """An HTTP server for ``state`` (a :class:`ViewerState`, or an app with ``respond``, see
    :class:`ViewerApp`) bound to localhost (``port=0`` picks a free port).

    Requests whose ``Host`` header is not localhost get 403. A ``POST`` must come from a page of
    localhost (``Origin``) with ``Content-Type: application/json`` (a cross-site form or ``fetch``
    without CORS cannot send that), else 403. A port out of range or in use is a ``ValueError``.
    """
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise ValueError("the viewer serves on localhost only")
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"port {port} is out of range: choose 1-65535, or 0 for any free port")
    app = state if hasattr(state, "respond") else ViewerApp(state)

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):  # keep the terminal quiet
            pass

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _serve(self, method: str, body: bytes = b"") -> None:
            if not is_local_host_header(self.headers.get("Host")):
                return self._send(403, b"forbidden: the viewer answers requests for localhost only", "text/plain")
            url = urlparse(self.path)
            try:
                return self._send(*app.respond(method, url.path, parse_qs(url.query), body))
            except (KeyError, ValueError, IndexError) as err:
                return self._send(400, json.dumps({"error": str(err)}).encode(), "application/json")

        def do_GET(self):  # noqa: N802 (http.server's name)
            self._serve("GET")

        def do_POST(self):  # noqa: N802
            if not is_local_host_header(self.headers.get("Host")) or not is_local_origin(self.headers.get("Origin")):
                return self._send(403, b"forbidden: the viewer answers requests for localhost only", "text/plain")
            if (self.headers.get("Content-Type") or "").split(";")[0].strip().lower() != "application/json":
                return self._send(403, b"forbidden: POST needs Content-Type: application/json", "text/plain")
            try:
                length = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                length = -1
            if not 0 <= length <= 1 << 20:
                return self._send(400, b"bad Content-Length", "text/plain")
            self._serve("POST", self.rfile.read(length))

    try:
        return ThreadingHTTPServer((host, port), Handler)
    except OSError as err:
        raise ValueError(_bind_message(err, host, port)) from None


def load_viewer_images(paths: list[str], max_side: int | None = 640, min_side: int = 8) -> list[np.ndarray]:
    """Load images for the viewer, downscaled so the longer side is at most ``max_side``; an image
    whose shorter side is then below ``min_side`` (one descriptor cell) is a ``ValueError`` naming it."""
    from cyclecorr.data.images import load_image

    out = []
    for p in paths:
        img = load_image(p)
        if max_side and max(img.shape[:2]) > max_side:
            s = max_side / max(img.shape[:2])
            img = np.asarray(Image.fromarray(img).resize((max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                                                         Image.BILINEAR))
        if min(img.shape[:2]) < min_side:
            scaled = f" after scaling to --max-side {max_side}" if max_side and img.shape[:2] != load_image(p).shape[:2] else ""
            raise ValueError(f"{p}: {img.shape[1]}x{img.shape[0]} pixels{scaled} is smaller than one descriptor cell "
                             f"({min_side}x{min_side} pixels); give a larger image")
        out.append(img)
    return out


__all__ = ["ViewerApp", "ViewerState", "check_port", "image_response", "is_local_host_header", "is_local_origin",
           "load_viewer_images", "make_server"]
