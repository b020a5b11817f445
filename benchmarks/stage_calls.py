"""The calls a pipeline run makes to some of its stages, for benchmarks that
time a stage on its own with the inputs a real run gives it."""

from __future__ import annotations

from mcubed import pipeline


def run_capturing(volumes, names: tuple[str, ...], params=None) -> dict[str, list[tuple]]:
    """Run the pipeline on ``volumes`` and return, for each function of
    `mcubed.pipeline` named in ``names``, its calls as ``(args, kwargs, result)``
    in call order. The functions are restored afterwards."""
    calls: dict[str, list[tuple]] = {name: [] for name in names}
    real = {name: getattr(pipeline, name) for name in names}

    def capturing(name: str):
        def call(*a, **k):
            out = real[name](*a, **k)
            calls[name].append((a, k, out))
            return out
        return call

    for name in names:
        setattr(pipeline, name, capturing(name))
    try:
        pipeline.run(volumes, params or pipeline.Parameters())
    finally:
        for name, fn in real.items():
            setattr(pipeline, name, fn)
    return calls
