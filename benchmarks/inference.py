"""The frozen image trunk at inference, eager against its optimised TorchScript graph
(lada.inference), on the default model at one thread, measured side by side in one run; and
what a training step no longer pays: ``LadaModel.train()`` and ``frozen_trunks()`` per call.

    python benchmarks/inference.py [--repeats 20] [--batches 1,4,8,64]

Ends with ``trunk: eager X ms vs graph Y ms per frame at batch 1 (R.RRx)``.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def per_frame_ms(fn, x: torch.Tensor, repeats: int) -> float:
    with torch.inference_mode():
        for _ in range(5):             # TorchScript's profiling executor optimises over the first calls
            fn(x)
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn(x)
    return (time.perf_counter() - t0) / repeats / x.shape[0] * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--batches", default="1,4,8,64")
    a = ap.parse_args()
    torch.set_num_threads(1)
    import yaml

    from lada.inference import trunk_graph
    from lada.model import LadaModel, ModelConfig
    from lada.primitives import PrimitiveSpec
    p = yaml.safe_load(open("params.yaml"))
    model = LadaModel(ModelConfig.from_params(p["model"]), PrimitiveSpec.from_params(p["primitives"])).eval()
    graph = trunk_graph(model)
    assert graph is not None, "the default model's trunk is frozen: it must compile"
    eager = model.clip.visual.trunk
    size = int(model.image_size)
    first = None
    for b in [int(s) for s in a.batches.split(",")]:
        x = torch.randn(b, 3, size, size, generator=torch.Generator().manual_seed(b))
        with torch.no_grad():
            diff = float((eager(x) - graph(x)).abs().max())
        reps = max(2, a.repeats // max(1, b // 4))
        e, g = per_frame_ms(eager, x, reps), per_frame_ms(graph, x, reps)
        print(f"batch {b:3d}: eager {e:6.2f} ms vs graph {g:6.2f} ms a frame ({e / g:.2f}x), max |diff| {diff:.1e}")
        assert diff < 1e-4, f"the graph's output differs by {diff} at batch {b}"
        first = first or (b, e, g)
    n = 200
    t0 = time.perf_counter()
    for _ in range(n):
        model.train()
    t_train = (time.perf_counter() - t0) / n * 1000
    t0 = time.perf_counter()
    for _ in range(n):
        model.frozen_trunks()
    t_frozen = (time.perf_counter() - t0) / n * 1000
    parts = [model.clip.visual.trunk, model.clip.text.transformer]
    t0 = time.perf_counter()
    for _ in range(n):                 # what frozen_trunks() did before its memo: walk both towers
        [not any(q.requires_grad for q in m.parameters()) for m in parts]
    t_walk = (time.perf_counter() - t0) / n * 1000
    print(f"LadaModel.train(): {t_train:.2f} ms a call (now once a run, and after each held-out evaluation); "
          f"frozen_trunks(): {t_frozen:.3f} ms a call (memoised parameter lists) vs {t_walk:.2f} ms walking "
          f"both towers, as it did (called at least twice a step)")
    b, e, g = first
    print(f"trunk: eager {e:.2f} ms vs graph {g:.2f} ms per frame at batch {b} ({e / g:.2f}x)")


if __name__ == "__main__":
    main()
