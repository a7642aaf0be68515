"""Alg. 1's denoiser update as the paper writes it, the reference the tests (and reproduction/bench_smile.py)
compare smile.update_denoiser with: the passes one by one, the time path computed once per row."""

import torch

import smile


def rowwise_forward(den, obs, act_t, t):
    """smile.Denoiser.forward the straightforward way: the time path computed once per row, not per step value."""
    t_emb = den.time_mlp(den.t_sinusoid[t])  # (B, in_dim)
    h = torch.cat([smile.standardise(den, obs), act_t], -1)
    for i, (proj, norm, linear) in enumerate(zip(den.time_proj, den.norms, den.linears)):
        h = linear(norm(h + proj(t_emb)))
        if i < len(den.linears) - 1:
            h = den.act(h)
    return h


def reference_update_denoiser(state, obs, act_0, passes=10, norm="l1"):
    """Alg. 1 as written: `passes` separate passes of Eq. 8, loss / passes accumulated, one step."""
    P = passes
    state.opt_denoiser.zero_grad(set_to_none=True)
    t, eps = smile.draw_t_eps(P * len(obs), act_0.shape[1], len(state.sigmas) - 1, state.gen, act_0.device)
    rowwise = lambda o, a, tt: rowwise_forward(state.denoiser, o, a, tt)  # noqa: E731
    total = 0.0
    for t_p, eps_p in zip(t.chunk(P), eps.chunk(P)):
        loss_p = smile.denoiser_loss(rowwise, obs, act_0, t_p, eps_p, state.sigmas, norm) / P
        loss_p.backward()
        total = total + loss_p.detach()
    state.opt_denoiser.step()
    return total
