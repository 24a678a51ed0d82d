import time, sys, jax, jax.numpy as jnp, numpy as np
from preco_jax.config import get_preset
from preco_jax.preco import make_preco
from preco_jax.train import make_train_step, make_optimizer, TrainState
print(jax.devices(), jax.__version__)
B, T = int(sys.argv[1]), int(sys.argv[2])
for remat in (True, False):
    cfg = get_preset("passive", batch_size=B, remat=remat)
    preco = make_preco(cfg)
    p = jax.jit(preco.init)(jax.random.PRNGKey(0))
    opt = make_optimizer(cfg)
    st = TrainState(p, opt.init(p), jnp.int32(0), jax.random.PRNGKey(1), jnp.int32(0), jnp.int32(0))
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(B, T, 132)).astype(np.float32); us = rng.uniform(-1, 1, (B, T, 13)).astype(np.float32)
    step = make_train_step(cfg)
    t = time.time(); st, out = step(st, xs, us); float(out["loss"]); tc = time.time() - t
    n = 20; t = time.time()
    for _ in range(n):
        st, out = step(st, xs, us); l = float(out["loss"])
    dt = (time.time() - t) / n
    ms = jax.devices()[0].memory_stats() or {}
    print(f"remat={remat} B={B} T={T}: compile+1st {tc:.1f}s, {1/dt:.2f} steps/s, loss {l:.3f}, peak GiB {ms.get('peak_bytes_in_use', 0)/2**30:.2f}", flush=True)
