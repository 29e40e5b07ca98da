"""ActionStateReread (§4.2) against an independent re-computation."""

from __future__ import annotations

import pytest
import torch

from lerobot_layerroute.routing import ActionStateReread

B, T, D, N_SRC = 2, 5, 8, 4
ATOL = 1e-5


def ref_rmsnorm(x: torch.Tensor, weight: torch.Tensor, eps: float) -> torch.Tensor:
    return x / torch.sqrt((x * x).mean(dim=-1, keepdim=True) + eps) * weight


def ref_reread(query, weight, eps, sources):
    """eta_{t,i} = q^T RMSNorm(A_{i,t}); rho = softmax_i(eta); a^_t = sum_i rho_{t,i} A_{i,t}."""
    n_b, n_t, _ = sources[0].shape
    rho = torch.empty(n_b, n_t, len(sources))
    a_hat = torch.zeros_like(sources[0], dtype=torch.float32)
    for b in range(n_b):
        for t in range(n_t):
            eta = torch.stack([torch.dot(query, ref_rmsnorm(s[b, t].float(), weight, eps)) for s in sources])
            rho[b, t] = torch.softmax(eta, dim=0)
            for i, s in enumerate(sources):
                a_hat[b, t] += rho[b, t, i] * s[b, t].float()
    return a_hat, rho


def make_sources(seed: int = 0, n: int = N_SRC):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(B, T, D, generator=g) * (1 + i) for i in range(n)]


def randomised(seed: int = 1, eps: float = 1e-6) -> ActionStateReread:
    torch.manual_seed(0)
    m = ActionStateReread(D, eps=eps)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        m.query.copy_(torch.randn(D, generator=g))
        m.norm.weight.copy_(1.0 + 0.5 * torch.randn(D, generator=g))
    return m


@pytest.mark.parametrize("n_sources", (1, 2, N_SRC))
def test_matches_reference(n_sources):
    m = randomised()
    sources = make_sources(n=n_sources)
    with torch.no_grad():
        a_hat, rho = m(sources)
        ref_a, ref_rho = ref_reread(m.query, m.norm.weight, 1e-6, sources)
    assert a_hat.shape == (B, T, D)
    assert rho.shape == (B, T, n_sources)
    assert rho.dtype == torch.float32
    torch.testing.assert_close(rho, ref_rho, atol=ATOL, rtol=0)
    torch.testing.assert_close(a_hat, ref_a, atol=ATOL, rtol=ATOL)
    torch.testing.assert_close(rho.sum(-1), torch.ones(B, T), atol=ATOL, rtol=0)


def test_eps_is_used():
    m = randomised(eps=0.5)
    sources = [s * 0.1 for s in make_sources()]  # small norms: eps matters
    with torch.no_grad():
        _, rho = m(sources)
        _, ref_rho = ref_reread(m.query, m.norm.weight, 0.5, sources)
        _, ref_rho_small_eps = ref_reread(m.query, m.norm.weight, 1e-6, sources)
    torch.testing.assert_close(rho, ref_rho, atol=ATOL, rtol=0)
    assert (rho - ref_rho_small_eps).abs().max() > 1e-3


def test_weights_are_token_specific():
    m = randomised()
    with torch.no_grad():
        _, rho = m(make_sources())
    # one query per site, but different tokens get different distributions
    assert (rho[:, 1:] - rho[:, :1]).abs().max() > 1e-2
    assert (rho[1] - rho[0]).abs().max() > 1e-2
    assert (rho - 1.0 / N_SRC).abs().max() > 1e-2


def test_zero_query_gives_uniform_mean():
    torch.manual_seed(0)
    m = ActionStateReread(D)
    assert torch.count_nonzero(m.query) == 0
    sources = make_sources()
    with torch.no_grad():
        a_hat, rho = m(sources)
    torch.testing.assert_close(rho, torch.full((B, T, N_SRC), 1.0 / N_SRC), atol=0, rtol=0)
    torch.testing.assert_close(a_hat, sum(sources) / N_SRC, atol=ATOL, rtol=ATOL)


def test_init_std_gives_nonzero_query():
    torch.manual_seed(0)
    m = ActionStateReread(D, init_std=0.02)
    assert torch.count_nonzero(m.query) == D
    assert m.query.abs().max() < 0.2


def test_single_source_is_identity():
    m = randomised()
    (src,) = make_sources(n=1)
    with torch.no_grad():
        a_hat, rho = m([src])
    torch.testing.assert_close(rho, torch.ones(B, T, 1), atol=0, rtol=0)
    torch.testing.assert_close(a_hat, src, atol=ATOL, rtol=ATOL)


def test_gradients_reach_query_norm_and_every_source():
    m = randomised()
    sources = [s.requires_grad_() for s in make_sources()]
    a_hat, _ = m(sources)
    w = torch.randn(a_hat.shape, generator=torch.Generator().manual_seed(7))
    (a_hat * w).sum().backward()
    assert {n for n, _ in m.named_parameters()} == {"query", "norm.weight"}
    assert m.query.grad is not None and m.query.grad.abs().max() > 1e-6
    assert m.norm.weight.grad is not None and m.norm.weight.grad.abs().max() > 1e-6
    for s in sources:
        assert s.grad is not None and s.grad.abs().max() > 1e-6


def test_gradient_through_scores_only():
    """With a loss on rho alone, gradients reach the query, norm and sources via eta."""
    m = randomised()
    sources = [s.requires_grad_() for s in make_sources()]
    _, rho = m(sources)
    w = torch.randn(rho.shape, generator=torch.Generator().manual_seed(8))
    (rho * w).sum().backward()
    assert m.query.grad.abs().max() > 1e-6
    assert m.norm.weight.grad.abs().max() > 1e-6
    for s in sources:
        assert s.grad.abs().max() > 1e-6


def test_bfloat16_sources():
    m = randomised()
    sources = [s.to(torch.bfloat16) for s in make_sources()]
    with torch.no_grad():
        a_hat, rho = m(sources)
        ref_a, ref_rho = ref_reread(m.query, m.norm.weight, 1e-6, sources)
    assert rho.dtype == torch.float32
    assert a_hat.dtype == torch.bfloat16
    torch.testing.assert_close(rho, ref_rho, atol=ATOL, rtol=0)
    torch.testing.assert_close(a_hat.float(), ref_a, atol=0.1, rtol=0.02)


def test_no_sources_raises():
    with pytest.raises(ValueError):
        ActionStateReread(D)([])


def test_read_from_memory_equals_forward_over_the_same_sources():
    from lerobot_layerroute.routing import ActionMemory

    torch.manual_seed(0)
    reread = ActionStateReread(16)
    with torch.no_grad():
        reread.query.normal_()
        reread.norm.weight.uniform_(0.5, 1.5)
    states = [torch.randn(2, 5, 16) for _ in range(4)]
    current = torch.randn(2, 5, 16)
    memory = ActionMemory()
    for s in states:
        memory.append(s)
    a_read, rho_read = reread.read(memory, current)
    a_fwd, rho_fwd = reread([*states, current])
    torch.testing.assert_close(a_read, a_fwd, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(rho_read, rho_fwd, rtol=1e-5, atol=1e-6)
    # An empty memory reads the current state alone.
    a_only, rho_only = reread.read(ActionMemory(), current)
    torch.testing.assert_close(a_only, current)
    assert rho_only.shape == (2, 5, 1)


def test_memory_snapshot_does_not_grow():
    from lerobot_layerroute.routing import ActionMemory

    memory = ActionMemory()
    memory.append(torch.randn(1, 2, 4))
    view = memory.snapshot()
    memory.append(torch.randn(1, 2, 4))
    assert len(view) == 1 and len(memory) == 2


def test_read_from_memory_has_the_gradients_of_forward():
    from lerobot_layerroute.routing import ActionMemory

    torch.manual_seed(1)
    reread = ActionStateReread(8, init_std=0.5)
    states = [torch.randn(2, 3, 8, requires_grad=True) for _ in range(3)]
    current = torch.randn(2, 3, 8, requires_grad=True)
    memory = ActionMemory()
    for s in states:
        memory.append(s)
    weights = torch.randn(2, 3, 8)
    grads = []
    for run in (lambda: reread.read(memory, current), lambda: reread([*states, current])):
        reread.zero_grad()
        for x in (*states, current):
            x.grad = None
        a_hat, rho = run()
        ((a_hat * weights).sum() + rho.square().sum()).backward()
        params = [reread.query.grad.clone(), reread.norm.weight.grad.clone()]
        grads.append([x.grad.clone() for x in (*states, current)] + params)
    for g_read, g_fwd in zip(*grads, strict=True):
        torch.testing.assert_close(g_read, g_fwd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_buffered_memory_reads_what_forward_reads(dtype):
    """Issue 23: the inference buffer (RMSNorm's scale folded into the query) gives forward's numbers."""
    from lerobot_layerroute.routing import ActionMemory, folded_queries

    torch.manual_seed(3)
    rereads = [ActionStateReread(16, init_std=0.5) for _ in range(3)]
    with torch.no_grad():
        for r in rereads:
            r.norm.weight.uniform_(0.5, 1.5)
    states = [torch.randn(2, 5, 16).to(dtype) * s for s in (0.01, 1.0, 30.0)]
    queries = folded_queries(rereads)
    assert queries.shape == (3, 16) and queries.dtype == torch.float32
    memory = ActionMemory(capacity=len(states))
    assert len(memory) == 0 and memory.stacked is None
    with torch.no_grad():
        for site, reread in enumerate(rereads):
            memory.append(states[site])
            current = torch.randn(2, 5, 16).to(dtype)
            a_buf, rho_buf = reread.read(memory, current, queries[site])
            a_fwd, rho_fwd = reread([*states[: site + 1], current])
            assert a_buf.dtype == dtype and rho_buf.shape == (2, 5, site + 2)
            torch.testing.assert_close(rho_buf, rho_fwd, rtol=1e-5, atol=1e-6)
            tol = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 0.02, "atol": 0.1}
            torch.testing.assert_close(a_buf.float(), a_fwd.float(), **tol)
            # Without a precomputed query the site folds its own.
            torch.testing.assert_close(reread.read(memory, current)[1], rho_buf)
        assert len(memory) == 3
        torch.testing.assert_close(memory.stacked, torch.stack(states, dim=2).float())
        with pytest.raises(ValueError, match="holds 3 states"):
            memory.append(states[0])
    with pytest.raises(RuntimeError, match="no snapshots"):
        memory.snapshot()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_producer_written_slot_reads_like_a_copied_current_state(dtype):
    """Issue 23: a current state written into ``current_slot`` (``out=``) is read without a copy."""
    from lerobot_layerroute.routing import ActionMemory, folded_queries

    torch.manual_seed(4)
    reread = ActionStateReread(16, init_std=0.5)
    with torch.no_grad():
        reread.norm.weight.uniform_(0.5, 1.5)
    (query,) = folded_queries([reread])
    states = [torch.randn(2, 5, 16).to(dtype) * s for s in (0.1, 3.0)]
    a, b = torch.randn(2, 5, 16).to(dtype), torch.randn(2, 5, 16).to(dtype)
    copied, written = ActionMemory(capacity=2), ActionMemory(capacity=2)
    with torch.no_grad():
        for s in states:
            copied.append(s)
            written.append(s)
        a_copy, rho_copy = reread.read(copied, a + b, query)
        slot = written.current_slot(a)
        assert slot.shape == (2, 5, 16) and slot.dtype == torch.float32
        current = torch.add(a, b, out=slot)
        assert current is slot
        before = written.stacked.clone()
        a_slot, rho_slot = reread.read(written, current, query)
        a_fwd, rho_fwd = reread([*states, a + b])
    assert a_slot.dtype == dtype  # the producer's dtype, not the buffer's
    torch.testing.assert_close(rho_slot, rho_copy, rtol=0, atol=0)
    torch.testing.assert_close(a_slot, a_copy, rtol=0, atol=0)
    torch.testing.assert_close(rho_slot, rho_fwd, rtol=1e-5, atol=1e-6)
    tol = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 0.02, "atol": 0.1}
    torch.testing.assert_close(a_slot.float(), a_fwd.float(), **tol)
    torch.testing.assert_close(written.stacked, before)  # the slot lies past the earlier states
    # A different tensor that merely equals the slot's contents is still copied.
    with torch.no_grad():
        other = torch.randn(2, 5, 16).to(dtype)
        _, rho_other = reread.read(written, other, query)
        torch.testing.assert_close(rho_other, reread([*states, other])[1], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(slot, other.float())


def test_unbuffered_memory_has_no_current_slot():
    from lerobot_layerroute.routing import ActionMemory

    with pytest.raises(RuntimeError, match="current slot"):
        ActionMemory().current_slot(torch.zeros(1, 2, 4))


#: Operators of one buffered read: one norm, one batched dot, one division, the softmax, one mix.
READ_OPS = 5


@pytest.mark.parametrize("written", [True, False])
def test_buffered_read_operator_count_does_not_grow_with_the_sources(written):
    """Issue 23: a site's read is READ_OPS operators (+1 copy unless the producer wrote the slot)."""
    from lerobot_layerroute.bench.op_count import OpCounterMode
    from lerobot_layerroute.routing import ActionMemory

    width = 64
    with torch.device("meta"), torch.no_grad():  # a buffered memory serves inference
        reread = ActionStateReread(width)
        query = reread.folded_query()
        counts = {}
        for n_earlier in (1, 5):
            memory = ActionMemory(capacity=6)
            for _ in range(n_earlier):
                memory.append(torch.empty(1, 16, width))
            a, b = torch.empty(1, 16, width), torch.empty(1, 16, width)
            current = torch.add(a, b, out=memory.current_slot(a)) if written else a + b
            counter = OpCounterMode()
            with counter:
                _, rho = reread.read(memory, current, query)
            assert rho.shape == (1, 16, n_earlier + 1)
            counts[n_earlier] = counter.counts
            assert counter.total == READ_OPS + (0 if written else 1), (n_earlier, dict(counter.counts))
            assert counter.counts["copy_"] == (0 if written else 1)
    assert counts[1] == counts[5]
