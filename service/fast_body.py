"""The nesting depth of a JSON body in one compiled pass: a speed trick for
:func:`dmin.service.body.json_depth`.

``json_depth`` finds the strings and brackets with a few numpy passes over the bytes, holding
the GIL for each; :func:`depth` reads the bytes once, with the GIL released, under the same
rules (an escaped backslash or quote is skipped, a quote opens or closes a string, brackets
outside strings count). :func:`dmin.motion.jit.enable` compiles it; tested against
``json_depth``'s numpy passes (tests/test_service_pipeline.py).
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray


def depth(a: Array, kinds: Array) -> int:
    """The maximum nesting depth of arrays and objects in the JSON text a (N,) uint8; kinds
    (256,) uint8 is :data:`KINDS` (0 for the bytes that change nothing, most of a body)."""
    d = 0
    best = 0
    inside = False
    skip = False
    for c in a:
        k = kinds[c]
        if skip:  # the byte after a backslash: an escaped backslash or quote is neither
            skip = False
            if k == 1 or k == 2:
                continue
        if k == 0:
            continue
        if k == 1:
            skip = True
        elif k == 2:
            inside = not inside
        elif not inside:
            if k == 3:
                d += 1
                if d > best:
                    best = d
            else:
                d -= 1
    return best


# The bytes :func:`depth` looks at: backslash 1, quote 2, [ and { 3, ] and } 4.
KINDS = np.zeros(256, dtype=np.uint8)
KINDS[92], KINDS[34] = 1, 2
KINDS[[91, 123]] = 3
KINDS[[93, 125]] = 4


JIT = ("depth",)


def warm() -> None:
    """Call the kernel once, compiling or loading it (on a read-only buffer, as a request's)."""
    depth(np.frombuffer(b'{"a": ["\\"", 1]}', dtype=np.uint8), KINDS)
