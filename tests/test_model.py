"""training.model: the generator's contract (known frames kept, unit quaternions, starts as
interpolation), batched vs single, ablation variants, discriminator and AIN shapes."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from dmin.motion.image import place  # noqa: E402
from dmin.training.model import AIN, AINConfig, Discriminator, Generator, GeneratorConfig  # noqa: E402

J, D, T = 22, 4 * 22 + 27, 112


def _canvas(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    img = rng.normal(size=(20, D)).astype(np.float32)
    q = img[:, : 4 * J].reshape(20, J, 4)
    img[:, : 4 * J] = (q / np.linalg.norm(q, axis=-1, keepdims=True)).reshape(20, -1)
    c, m, _ = place(img[:10], img[10:], n, T)
    return torch.from_numpy(c)[None], torch.from_numpy(m)[None]


def _perturbed(cfg: GeneratorConfig) -> Generator:
    torch.manual_seed(0)
    g = Generator(cfg)
    torch.nn.init.normal_(g.out.weight, std=1e-2)
    return g.eval()


@pytest.mark.parametrize("n", [1, 17, 45, 90])
def test_known_frames_kept_and_unit_quaternions(n):
    g = _perturbed(GeneratorConfig(channels=16, max_channels=16))
    x, m = _canvas(n)
    with torch.no_grad():
        y = g(x, m)
    gap = m[0, :, 0] > 0.5
    assert torch.equal(y[0, ~gap], x[0, ~gap])
    q = y[0, gap, : 4 * J].reshape(-1, J, 4)
    torch.testing.assert_close(torch.linalg.vector_norm(q, dim=-1), torch.ones(q.shape[:2]), atol=1e-5, rtol=0)
    assert not torch.allclose(y[0, gap], g.interpolate(x, m[..., 0])[0, gap])


def test_untrained_generator_is_the_interpolation():
    """The output layer starts at zero, so training starts from the Interp baseline."""
    g = Generator(GeneratorConfig(channels=16, max_channels=16, seam_frames=0)).eval()
    x, m = _canvas(30)
    with torch.no_grad():
        y = g(x, m)
        lerp = g.interpolate(x, m[..., 0])
    gap = m[0, :, 0] > 0.5
    s = int(torch.nonzero(gap)[0])
    # The root column is a straight line between the keys.
    a, b = x[0, s - 1, 4 * J : 4 * J + 3], x[0, s + 30, 4 * J : 4 * J + 3]
    torch.testing.assert_close(y[0, s + 14, 4 * J : 4 * J + 3], a + (b - a) * 15 / 31)
    torch.testing.assert_close(y[0, gap, 4 * J :], lerp[0, gap, 4 * J :])


def test_batched_equals_single():
    g = _perturbed(GeneratorConfig(channels=16, max_channels=16))
    xs, ms = zip(*[_canvas(n, seed=n) for n in (3, 30, 80)], strict=True)
    with torch.no_grad():
        batched = g(torch.cat(xs), torch.cat(ms))
        for i, (x, m) in enumerate(zip(xs, ms, strict=True)):
            torch.testing.assert_close(batched[i : i + 1], g(x, m), atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "cfg",
    [
        GeneratorConfig(channels=16, max_channels=16, adain=False),
        GeneratorConfig(channels=16, max_channels=16, swish=False),
        GeneratorConfig(channels=16, max_channels=16, arch="unet"),
    ],
    ids=["no-adain", "relu", "unet"],
)
def test_ablations_train(cfg):
    g = Generator(cfg)
    x, m = _canvas(20)
    out, raw_z = g(x, m, raw=True)
    raw_z.abs().mean().backward()
    assert all(p.grad is not None for p in g.parameters() if p.requires_grad)
    assert out.shape == x.shape
    if not cfg.adain:
        assert g.adain is None
    if not cfg.swish:
        assert not any(isinstance(mod, torch.nn.SiLU) for mod in g.modules())


def test_discriminator_is_patchgan():
    d = Discriminator(D)
    logits = d(torch.randn(4, T, D), torch.zeros(4, T))
    assert logits.shape == (4, 1, T // 8)


def test_ain_shapes():
    a = AIN(AINConfig(width=D)).eval()
    assert a(torch.randn(3, 20, D)).shape == (3, 5)
    h = AIN(AINConfig(width=D, hint=True, points=(D - 27, D))).eval()
    assert h(torch.randn(3, 20, D)).shape == (3, 5)


def test_ain_prior_adds_the_hints_log_likelihood_by_a_learned_trust():
    """``prior``: logits = the layer's + softplus(trust) * the estimate's log-likelihood. No
    trust leaves the layer's logits; a large one makes the class nearest the estimate win."""
    torch.manual_seed(0)
    cfg = AINConfig(width=D, hint=True, points=(D - 27, D), prior=True)
    a = AIN(cfg).eval()
    x = torch.randn(4, 20, D)
    x[..., D - 27 :] *= 30.0
    with torch.no_grad():
        plain = AIN(AINConfig(width=D, hint=True, points=(D - 27, D)))
        plain.load_state_dict({k: v for k, v in a.state_dict().items() if not k.startswith("trust.")})
        plain.eval()
        a.trust.weight.zero_()
        a.trust.bias.fill_(-60.0)
        torch.testing.assert_close(a(x), plain(x))
        a.trust.bias.fill_(1e4)
        frames, _, _ = a.hint_frames(x)
        nearest = torch.argmin((torch.log1p(frames)[:, None] - a.centres).abs(), dim=1)
        assert torch.equal(a(x).argmax(1), nearest)
    with pytest.raises(ValueError, match="hint"):
        AIN(AINConfig(width=D, prior=True))


def test_ain_sharp_prior_is_a_second_likelihood_with_its_own_trust():
    """``sharp_width``: the trust layer has a second output that weighs the estimate's
    log-likelihood at the narrow width; off (bias -inf-like), the logits are the one-width
    prior's; on, an estimate between two classes picks the nearer one even where the layer's
    logits and the wide likelihood's trust favour the other."""
    torch.manual_seed(0)
    cfg = AINConfig(width=D, hint=True, points=(D - 27, D), prior=True, sharp_width=0.1)
    a = AIN(cfg).eval()
    assert a.trust.out_features == 2 and float(a.trust.bias[1]) == -4.0
    x = torch.randn(6, 20, D)
    x[..., D - 27 :] *= 30.0
    with torch.no_grad():
        a.trust.weight.zero_()
        a.trust.bias.copy_(torch.tensor([2.0, -60.0]))
        wide = AIN(AINConfig(width=D, hint=True, points=(D - 27, D), prior=True))
        state = dict(a.state_dict())
        state["trust.weight"], state["trust.bias"] = state["trust.weight"][:1], state["trust.bias"][:1]
        wide.load_state_dict(state)
        wide.eval()
        torch.testing.assert_close(a(x), wide(x), rtol=1e-5, atol=1e-4)
        # The layer favours the last class with a margin the wide prior cannot overturn.
        a.fc.weight.zero_()
        a.fc.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 0.0, 50.0]))
        a.trust.bias.copy_(torch.tensor([2.0, 1e3]))
        frames, _, _ = a.hint_frames(x)
        nearest = torch.argmin((torch.log1p(frames)[:, None] - a.centres).abs(), dim=1)
        assert torch.equal(a(x).argmax(1), nearest)
    with pytest.raises(ValueError, match="prior"):
        AIN(AINConfig(width=D, hint=True, points=(D - 27, D), sharp_width=0.1))


@pytest.mark.parametrize("gap", [5, 30, 85])
def test_ain_hint_is_exact_for_steady_motion(gap):
    """Points moving at one velocity through both contexts and the gap: distance over speed is
    the gap; a still pair gives no estimate (0) rather than a division by zero."""
    a = AIN(AINConfig(width=D, hint=True, points=(D - 27, D))).eval()
    c = 10
    t = torch.cat([torch.arange(c), torch.arange(c) + c + gap]).double()  # frame times, the gap hidden
    v = torch.tensor([3.0, 0.0, -1.5], dtype=torch.float64)  # per frame
    img = torch.zeros(2, 2 * c, D, dtype=torch.float64)
    base = torch.randn(9, 3, dtype=torch.float64) * 20.0
    img[0, :, D - 27 :] = (base[None] + t[:, None, None] * v).reshape(2 * c, 27)
    img[1, :, D - 27 :] = base.reshape(1, 27)  # standing still
    frames, dist, speed = a.hint_frames(img)
    torch.testing.assert_close(frames[0], torch.tensor(float(gap), dtype=torch.float64))
    torch.testing.assert_close(speed[0], torch.linalg.vector_norm(v))
    assert frames[1] == 0.0 and dist[1] == 0.0


def test_seams_are_velocity_matched():
    """The first and last generated rows continue the context's velocity (root columns are
    plain numbers, so exact), and rows far from the seams are left as the network made them."""
    g = _perturbed(GeneratorConfig(channels=16, max_channels=16, seam_frames=5))
    x, m = _canvas(40)
    with torch.no_grad():
        y = g(x, m)
        plain = g.forward_raw(x, m)[0]
    s = int(torch.nonzero(m[0, :, 0])[0])
    e = s + 40
    r = slice(4 * J, 4 * J + 3)
    torch.testing.assert_close(y[0, s, r], 2 * x[0, s - 1, r] - x[0, s - 2, r])
    torch.testing.assert_close(y[0, e - 1, r], 2 * x[0, e, r] - x[0, e + 1, r])
    torch.testing.assert_close(y[0, s + 10 : e - 10], plain[0, s + 10 : e - 10])
    gap = m[0, :, 0] > 0.5
    assert torch.equal(y[0, ~gap], x[0, ~gap])
    q = y[0, gap, : 4 * J].reshape(-1, J, 4)
    torch.testing.assert_close(torch.linalg.vector_norm(q, dim=-1), torch.ones(q.shape[:2]), atol=1e-5, rtol=0)


def _single_gap_reference(motion: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
    """The interpolation between the two rows around one gap, written out row by row."""
    out = motion.clone()
    for b in range(len(motion)):
        rows = torch.nonzero(gap[b] > 0.5)[:, 0]
        s, e = int(rows[0]), int(rows[-1]) + 1
        xa, xb = motion[b, s - 1].clone(), motion[b, e].clone()
        qa, qb = xa[: 4 * J].reshape(J, 4), xb[: 4 * J].reshape(J, 4)
        flip = (qa * qb).sum(-1) < 0
        qb[flip] = -qb[flip]
        xb[: 4 * J] = qb.reshape(-1)
        for k, t in enumerate(range(s, e), start=1):
            out[b, t] = xa + (xb - xa) * k / (e - s + 1)
    return out


@pytest.mark.parametrize("n", [1, 2, 30, 90])
def test_interpolation_of_one_gap(n):
    g = Generator(GeneratorConfig(channels=16, max_channels=16))
    x, m = _canvas(n, seed=n)
    torch.testing.assert_close(g.interpolate(x, m[..., 0]), _single_gap_reference(x, m[..., 0]))


def test_inner_keys_split_the_interpolation_and_are_kept():
    """Known rows inside the gap: each run of gap rows goes straight between its own ends, and
    the keys come out exactly (the generated rows around them are velocity-matched)."""
    g = _perturbed(GeneratorConfig(channels=16, max_channels=16))
    x, m = _canvas(40, seed=3)
    s = int(torch.nonzero(m[0, :, 0] > 0.5)[0])
    rng = np.random.default_rng(1)
    keys = [s + 9, s + 10, s + 25]
    key_rows = torch.from_numpy(rng.normal(size=(3, D)).astype(np.float32))
    x[0, keys] = key_rows
    m[0, keys, 0], m[0, keys, 1] = 0.0, 1.0
    lerp = g.interpolate(x, m[..., 0])
    torch.testing.assert_close(lerp[0, keys], key_rows)
    a, b = x[0, s + 10, 4 * J :], x[0, s + 25, 4 * J :]  # the run between the second and third key
    torch.testing.assert_close(lerp[0, s + 17, 4 * J :], a + (b - a) * 7 / 15)
    with torch.no_grad():
        y = g(x, m)
    torch.testing.assert_close(y[0, keys], key_rows)
    assert torch.isfinite(y).all()


def test_root_path_replaces_the_interpolated_root():
    g = Generator(GeneratorConfig(channels=16, max_channels=16, seam_frames=0)).eval()
    x, m = _canvas(20, seed=4)
    s = int(torch.nonzero(m[0, :, 0] > 0.5)[0])
    rows = torch.arange(s + 2, s + 12)
    path = torch.randn(len(rows), 3)
    x[0, rows, 4 * J : 4 * J + 3] = path
    m[0, rows, 2] = 1.0
    with torch.no_grad():
        y = g(x, m)
    # An untrained network is the filled canvas: the path where it is given.
    torch.testing.assert_close(y[0, rows, 4 * J : 4 * J + 3], path)
    plain = g.interpolate(x, m[..., 0])
    torch.testing.assert_close(y[0, s + 15, 4 * J : 4 * J + 3], plain[0, s + 15, 4 * J : 4 * J + 3])


def test_a_two_channel_model_and_mask():
    """Models from before inner keys read (gap, known); a 3-channel model given a 2-channel
    mask reads it as no root path."""
    x, m = _canvas(15)
    old = _perturbed(GeneratorConfig(channels=16, max_channels=16, mask_channels=2))
    new = _perturbed(GeneratorConfig(channels=16, max_channels=16))
    with torch.no_grad():
        assert old(x, m).shape == x.shape
        torch.testing.assert_close(new(x, m[..., :2]), new(x, m))


def test_seams_at_an_inner_key_share_one_velocity():
    """A kink at an inner key (the rows on its two sides leave it at different velocities)
    is smoothed: both runs leave the key at the central difference of its neighbours."""
    g = Generator(GeneratorConfig(channels=16, max_channels=16))
    x, m = _canvas(40, seed=5)
    s = int(torch.nonzero(m[0, :, 0] > 0.5)[0])
    k = s + 20
    m[0, k, 0], m[0, k, 1] = 0.0, 1.0
    t = torch.arange(T, dtype=torch.float32)[:, None]
    out = x.clone()
    c = slice(4 * J, D)  # positions: a straight line with a bend at the key
    line = 3.0 * (t - k) + torch.where(t > k, 2.0 * (t - k), torch.zeros_like(t))
    out[0, s : s + 40, c] = line[s : s + 40]
    x[0, k, c] = line[k]
    out[0, k] = x[0, k]
    jump = lambda y: (y[0, k + 1, c] - 2 * y[0, k, c] + y[0, k - 1, c]).abs().max()  # noqa: E731
    assert float(jump(out)) == pytest.approx(2.0)
    with torch.no_grad():
        res = g.match_seams(x, out, m[..., 0])
    assert float(jump(res)) < 1e-4
    torch.testing.assert_close(res[0, k], x[0, k])


def _hermite_reference(x: torch.Tensor, gap: torch.Tensor, k: float) -> torch.Tensor:
    """Row by row: each run of gap rows on the cubic Hermite between its known ends, with the
    known neighbour's velocity as the tangent (the chord's beside an inner key), that tangent's
    departure from the chord scaled by min(1, k / span)."""
    out = x.clone()
    g = gap[0] > 0.5
    rows = x[0].numpy().astype(np.float64)

    def same(q, ref):  # quaternions of row q in the hemispheres of row ref
        q = q.copy()
        for j in range(J):
            if np.dot(q[4 * j : 4 * j + 4], ref[4 * j : 4 * j + 4]) < 0:
                q[4 * j : 4 * j + 4] *= -1
        return q

    t = 0
    while t < T:
        if not g[t]:
            t += 1
            continue
        a = t - 1
        b = t
        while g[b]:
            b += 1
        xa, xb = rows[a], same(rows[b], rows[a])
        span = b - a
        chord = (xb - xa) / span
        ma = xa - same(rows[a - 1], xa) if not g[a - 1] else chord
        mb = same(rows[b + 1], xb) - xb if not g[b + 1] else chord
        sig = min(1.0, k / span)
        for r in range(a + 1, b):
            s = (r - a) / span
            h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
            ta, tb = chord + sig * (ma - chord), chord + sig * (mb - chord)
            out[0, r] = torch.from_numpy(h00 * xa + h10 * span * ta + h01 * xb + h11 * span * tb)
        t = b
    return out


@pytest.mark.parametrize("n, k", [(1, 30.0), (12, 30.0), (45, 30.0), (90, 30.0), (30, 8.0)])
def test_hermite_base_is_the_cubic_through_the_keys_velocities(n, k):
    """``tangent_frames``: the gap rows start on a Hermite curve that leaves and meets the
    context at its own velocities (inner keys split it; beside a key the chord is the
    tangent), and an untrained network is that curve."""
    cfg = GeneratorConfig(channels=16, max_channels=16, seam_frames=0, tangent_frames=k)
    g = Generator(cfg).eval()
    x, m = _canvas(n, seed=n)
    gap = m[..., 0].clone()
    if n >= 30:  # an inner key
        s = int(torch.nonzero(gap[0] > 0.5)[0])
        gap[0, s + n // 3] = 0.0
        m[0, s + n // 3, 0], m[0, s + n // 3, 1] = 0.0, 1.0
    want = _hermite_reference(x, gap, k)
    base = g.base(x, gap)
    torch.testing.assert_close(base, want, atol=1e-4, rtol=1e-4)
    with torch.no_grad():
        y = g(x, m)
    gp = gap[0] > 0.5
    torch.testing.assert_close(y[0, gp, 4 * J :], want[0, gp, 4 * J :], atol=1e-4, rtol=1e-4)
    assert not torch.allclose(base[0, gp], g.interpolate(x, gap)[0, gp])


def test_hermite_base_keeps_a_steady_motion():
    """A context moving at one velocity on both sides, in line with the keys, is filled exactly
    along that line: the Hermite base reduces to the interpolation there."""
    g = Generator(GeneratorConfig(channels=16, max_channels=16, tangent_frames=30.0))
    x, m = _canvas(20, seed=5)
    line = torch.arange(T, dtype=torch.float32)[:, None] * torch.linspace(-1.0, 1.0, D - 4 * J)[None]
    x[0, :, 4 * J :] = line
    base = g.base(x, m[..., 0])
    torch.testing.assert_close(base[0, :, 4 * J :], line, atol=1e-4, rtol=0)


@pytest.mark.parametrize("n", [1, 12, 45])
def test_the_services_hermite_is_the_graphs_base(n):
    """motion.interp.hermite (the still-pair blend's target) computes the graph's base from
    the two frames on each side of the gap: the quaternions up to their normalisation."""
    from dmin.motion.interp import hermite

    g = Generator(GeneratorConfig(channels=16, max_channels=16, tangent_frames=30.0))
    x, m = _canvas(n, seed=7 + n)
    gap = m[0, :, 0] > 0.5
    s = int(torch.nonzero(gap)[0])
    rows = x[0, [s - 2, s - 1, s + n, s + n + 1]].double().numpy()
    edges = (rows[:, : 4 * J].reshape(4, J, 4), rows[:, 4 * J :].reshape(4, -1, 3))
    r, p = hermite(edges, n, 30.0)
    base = g.base(x, m[..., 0])[0, gap].double().numpy()
    q = base[:, : 4 * J].reshape(n, J, 4)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.abs((q * r).sum(-1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(p.reshape(n, -1), base[:, 4 * J :], atol=1e-4)


def test_base_gate_moves_the_fill_between_hermite_and_linear():
    """``base_gate``: a zero head is the Hermite base; a head of 1 everywhere the linear one,
    -1 twice the Hermite's lift; known rows stay exact either way, and it trains."""
    cfg = GeneratorConfig(channels=16, max_channels=16, seam_frames=0, tangent_frames=30.0, base_gate=True)
    g = Generator(cfg).eval()
    x, m = _canvas(40, seed=3)
    gap = m[0, :, 0] > 0.5
    herm, lin = g.base(x, m[..., 0]), g.interpolate(x, m[..., 0])
    pos = slice(4 * J, D)  # positions: not renormalised like the quaternions
    with torch.no_grad():
        torch.testing.assert_close(g(x, m)[0, gap, pos], herm[0, gap, pos], atol=1e-4, rtol=0)
        for bias, want in ((1.0, lin), (-1.0, 2.0 * herm - lin), (3.0, lin)):
            g.gate.bias.fill_(bias)  # type: ignore[union-attr]
            y = g(x, m)
            torch.testing.assert_close(y[0, gap, pos], want[0, gap, pos], atol=1e-4, rtol=1e-4)
            assert torch.equal(y[0, ~gap], x[0, ~gap])
    g.gate.bias.data.zero_()  # type: ignore[union-attr]
    g.train()
    _, raw_z = g(x, m, raw=True)
    raw_z.abs().mean().backward()
    assert g.gate is not None and g.gate.weight.grad is not None and g.gate.weight.grad.abs().sum() > 0
    assert Generator(GeneratorConfig(channels=16, max_channels=16, base_gate=True)).gate is None  # linear base: nothing to gate
