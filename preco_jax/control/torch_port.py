"""The PreCo rollout and the MPC planner in PyTorch, for ``experiments/bench_planner.py``'s
speed comparison: the same network (the JAX weights copied over) and the same algorithm as
``model/preco.py`` and ``control/planner.py`` (projected Adam, Adam reset each replan,
max Renyi-2 entropy cost). PyTorch is optional and used only there: the functions take the
``torch`` module as an argument, so importing this module never imports it. Tensors are
``[B, ...]``: ``h [B, S]``, controls ``[B, T, A]``.
"""

from __future__ import annotations

import functools

import numpy as np


def port_preco(torch, params, preco_config, device):
    """Copies the PreCo weights; returns (predict, decode, step_cost) on [B, ...] tensors."""
    assert preco_config.activation == "relu"
    net, nz = params["net"], params["normalizer"]
    hs = preco_config.preco_hidden_size
    d, k = preco_config.observation_size, preco_config.likelihood_num_components

    def t(x):
        return torch.as_tensor(np.array(x), dtype=torch.float32, device=device)

    def mlp_layers(p, depth):
        names = [f"hidden_{i}" for i in range(depth)] + ["out"]
        return [(t(p[n]["kernel"]), t(p[n]["bias"])) for n in names]

    embed = mlp_layers(net["control_embed"], preco_config.control_embed_depth)
    heads = {
        name: mlp_layers(net[name], depth)
        for name, depth in (
            ("mean_head", preco_config.mean_depth),
            ("stddev_head", preco_config.stddev_depth),
            ("mixture_head", preco_config.likelihood_mixture_depth),
        )
    }
    lstm = net["predictor"]
    w_x = t(np.concatenate([lstm[g]["kernel"] for g in ("ii", "if", "ig", "io")], axis=1))
    w_h = t(np.concatenate([lstm[g]["kernel"] for g in ("hi", "hf", "hg", "ho")], axis=1))
    b = t(np.concatenate([lstm[g]["bias"] for g in ("hi", "hf", "hg", "ho")]))
    am, as_ = t(nz["act_mean"]), t(nz["act_std"])
    om, os_ = t(nz["obs_mean"])[:, None], t(nz["obs_std"])[:, None]
    log_2pi = float(np.log(2 * np.pi))
    min_std = preco_config.min_stddev

    def mlp(layers, x, activate_output):
        for i, (w, bias) in enumerate(layers):
            x = x @ w + bias
            if i < len(layers) - 1 or activate_output:
                x = torch.relu(x)
        return x

    def predict(h, u):
        c, o = h[:, :hs], h[:, hs:]
        x = mlp(embed, (u - am) / as_, True)
        i, f, g, og = (x @ w_x + o @ w_h + b).chunk(4, dim=-1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.cat([c, torch.sigmoid(og) * torch.tanh(c)], dim=-1)

    def decode(h):
        o = h[:, hs:]
        means = mlp(heads["mean_head"], o, False).reshape(-1, d, k)
        std = torch.nn.functional.softplus(mlp(heads["stddev_head"], o, False)) + min_std
        logits = mlp(heads["mixture_head"], o, False).reshape(-1, d, k)
        return logits, om + os_ * means, os_ * std.reshape(-1, d, k)

    def renyi2(logits, means, std):
        log_w = torch.log_softmax(logits, dim=-1)
        var = std**2
        pair_var = var[..., :, None] + var[..., None, :]
        diff = means[..., :, None] - means[..., None, :]
        log_overlap = -0.5 * diff**2 / pair_var - 0.5 * (log_2pi + torch.log(pair_var))
        terms = log_w[..., :, None] + log_w[..., None, :] + log_overlap
        return -torch.logsumexp(terms.flatten(-2), dim=-1)

    def step_cost(h, u_t):
        """One planning step: [B, S], [B, A] -> (h_next [B, S], -sum_i H_2 [B])."""
        h = predict(h, u_t)
        return h, -renyi2(*decode(h)).sum(-1)

    return predict, decode, step_cost


def total_cost_of(step_cost):
    def total_cost(h, u):
        """[B, S], [B, T, A] -> per-env total cost [B]."""
        total = 0.0
        for step in range(u.shape[1]):
            h, c = step_cost(h, u[:, step])
            total = total + c
        return total

    return total_cost


def project(torch, u, u_prev, box, slew):
    """``planner.project`` in torch: the box, then the slew bound step by step."""
    prev = u_prev.clamp(-box, box)
    out = []
    for step in range(u.shape[1]):
        lo = (prev - slew).clamp(min=-box)
        hi = (prev + slew).clamp(max=box)
        prev = torch.minimum(torch.maximum(u[:, step], lo), hi)
        out.append(prev)
    return torch.stack(out, dim=1)


def make_plan(torch, step_cost, config, device, variant: str, compile_mode: str = "default"):
    """variant: torch_eager; torch_compile (compiles the per-step cell and the projection:
    short compile, Python loop over time); torch_compile_rollout (compiles the whole unrolled
    horizon: the closest to what XLA sees, but compile time grows with the horizon)."""

    def project_(u, u_prev):
        return project(torch, u, u_prev, config.box, config.slew)

    total_cost = total_cost_of(step_cost)
    if variant != "torch_eager":
        torch._dynamo.config.cache_size_limit = 64
        compile_ = functools.partial(torch.compile, mode=compile_mode, dynamic=False)
        project_ = compile_(project_)
        if variant == "torch_compile":
            total_cost = total_cost_of(compile_(step_cost))
        else:
            total_cost = compile_(total_cost)

    def plan(h, u_init, u_prev):
        """Same algorithm as preco_jax.control.planner (reset Adam each replan); returns
        (controls [B, T, A], objective [iterations + 1, B])."""
        with torch.no_grad():
            u = project_(u_init, u_prev).clone()
        u.requires_grad_(True)
        opt = torch.optim.Adam([u], lr=config.learning_rate, fused=device.type == "cuda")
        objective = []
        for _ in range(config.iterations):
            costs = total_cost(h, u)
            opt.zero_grad(set_to_none=True)
            costs.sum().backward()  # envs are independent: d(sum)/du_b = d(cost_b)/du_b
            opt.step()
            with torch.no_grad():
                u.copy_(project_(u, u_prev))
            objective.append(costs.detach())
        with torch.no_grad():
            objective.append(total_cost(h, u))
        return u.detach(), torch.stack(objective)

    return plan
