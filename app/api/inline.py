"""The Content-Security-Policy sources of the pages that run inline code: the viser client and
the docs page. Each inline script is allowed by its sha256 hash (never ``'unsafe-inline'``),
computed at start-up from the very files that are served, so the policy follows an upgrade of
viser or FastAPI by itself.

The viser client (``viser/client/build/index.html``) is one file: an inline bootstrap script
whose ``data-p`` attribute holds the client's stylesheet and module script, zstd-compressed and
written in an 88-character alphabet (5 characters per 4 bytes). The bootstrap decompresses them
with WebAssembly and inserts them as a ``<style>`` and a ``<script type="module">`` element with
that text, so the policy needs the hashes of those two texts as well:
:func:`viser_client_payload` unpacks them here the same way.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import html
import logging
import re
from pathlib import Path

import numpy as np
import zstandard

__all__ = ["source_hash", "inline_scripts", "viser_client_payload", "viser_client_sources"]

log = logging.getLogger(__name__)

_SCRIPT = re.compile(r"<script\b([^>]*)>(.*?)</script\s*>", re.S | re.I)
_ALPHABET = re.compile(r'const A="((?:[^"\\]|\\.)*)"')


def source_hash(text: str) -> str:
    """The CSP hash source of an inline script or style: ``'sha256-<base64>'`` of its UTF-8."""
    digest = hashlib.sha256(text.encode("utf-8")).digest()
    return f"'sha256-{base64.b64encode(digest).decode('ascii')}'"


def inline_scripts(page: str) -> list[tuple[str, str]]:
    """``(attributes, text)`` of every ``<script>`` element of ``page`` without a ``src``."""
    return [(m.group(1), m.group(2)) for m in _SCRIPT.finditer(page)
            if not re.search(r"\bsrc\s*=", m.group(1), re.I)]


def _attribute(attrs: str, name: str) -> str:
    m = re.search(rf'\b{re.escape(name)}="([^"]*)"', attrs)
    if m is None:
        raise ValueError(f"the viser client's bootstrap script has no {name} attribute")
    return html.unescape(m.group(1))


def _decode88(text: str, alphabet: str) -> bytes:
    """The bootstrap's ``de()``: each 5 characters are 4 bytes (base 88, big-endian); a tail of
    r characters is r - 1 bytes."""
    if len(alphabet) != 88:
        raise ValueError(f"the viser client's alphabet has {len(alphabet)} characters, not 88")
    table = np.zeros(128, np.int64)
    table[np.frombuffer(alphabet.encode("ascii"), np.uint8)] = np.arange(88)
    chars = np.frombuffer(text.encode("ascii"), np.uint8)
    n, r = divmod(len(chars), 5)
    groups = table[chars[: 5 * n].reshape(n, 5)]
    value = np.zeros(n, np.int64)
    for j in range(5):
        value = value * 88 + groups[:, j]
    out = np.stack([(value >> s) & 255 for s in (24, 16, 8, 0)], axis=1).astype(np.uint8).tobytes()
    if r:
        tail = 0
        for c in chars[5 * n:]:
            tail = tail * 88 + int(table[c])
        out += tail.to_bytes(r - 1, "big")
    return out


def viser_client_payload(index_html: str) -> tuple[str, str, str]:
    """``(bootstrap script, stylesheet, module script)``: the texts the viser client's page runs
    inline; ``ValueError`` if the page is not built the way this expects."""
    scripts = inline_scripts(index_html)
    if len(scripts) != 1:
        raise ValueError(f"the viser client has {len(scripts)} inline scripts, expected 1")
    attrs, bootstrap = scripts[0]
    alphabet_m = _ALPHABET.search(bootstrap)
    if alphabet_m is None:
        raise ValueError("the viser client's bootstrap script has no alphabet")
    alphabet = re.sub(r"\\(.)", r"\1", alphabet_m.group(1))
    style_bytes, code_bytes = int(_attribute(attrs, "data-ss")), int(_attribute(attrs, "data-cs"))
    packed = _decode88(_attribute(attrs, "data-p"), alphabet)
    raw = zstandard.ZstdDecompressor().decompress(packed, max_output_size=style_bytes + code_bytes)
    if len(raw) != style_bytes + code_bytes:
        raise ValueError(f"the viser client unpacks to {len(raw)} bytes, "
                         f"not {style_bytes} + {code_bytes}")

    def text(b: bytes) -> str:  # as the browser's TextDecoder("utf-8") reads it
        return b.decode("utf-8", "replace").removeprefix("\ufeff")

    return bootstrap, text(raw[:style_bytes]), text(raw[style_bytes:])


@functools.cache
def viser_client_sources(index_html: Path) -> dict[str, tuple[str, ...]]:
    """The directives the viser client needs on top of the base policy (why each: in
    ``docs/security.md``). If its page cannot be unpacked (a viser release built differently),
    its inline scripts are allowed with ``'unsafe-inline'`` and a warning is logged."""
    try:
        bootstrap, _, code = viser_client_payload(index_html.read_text(encoding="utf-8"))
        scripts: tuple[str, ...] = (source_hash(bootstrap), source_hash(code))
    except (OSError, ValueError, zstandard.ZstdError) as exc:
        log.warning("the viser client's inline scripts could not be hashed (%s); its policy "
                    "allows 'unsafe-inline' scripts", exc)
        scripts = ("'unsafe-inline'",)
    return {
        # the bootstrap and the module it inserts; the bootstrap's zstd decoder is WebAssembly
        # ('wasm-unsafe-eval'); the Gaussian-splat sorter that the module sets up at start-up is
        # Emscripten's embind, which builds its bindings with Function() ('unsafe-eval': without
        # it the client throws, though replays never use splats)
        "script-src": ("'self'", *scripts, "'wasm-unsafe-eval'", "'unsafe-eval'"),
        # Mantine (the client's UI kit) inserts <style> elements whose text depends on the theme
        "style-src": ("'self'", "'unsafe-inline'"),
        # the environment map (a JPEG) and the sorter's wasm are fetched from data: URLs
        "connect-src": ("'self'", "data:"),
        # an image node's pictures (a Gymnasium environment's frames) are loaded from blob:
        # URLs of the recording's own bytes
        "img-src": ("'self'", "data:", "blob:"),
    }
