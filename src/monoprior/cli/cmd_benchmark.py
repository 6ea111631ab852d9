"""``monoprior benchmark``: per-keyframe latency (prior / cost volume and fusion / rest) and peak memory."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from tyro.conf import arg

from monoprior.config import ConfigError

NAME = "benchmark"
HELP = "time the MPF network per keyframe (batch 1, after warm-up, median of repeats)"
DESCRIPTION = (
    "Times one keyframe of the MPF network on synthetic inputs at the config's size: the monocular prior "
    "(FastDepth through monoprior.priors when --prior-weights is given, else a stand-in of similar cost; "
    "none for the base ablation), the cost volume and fusion (matching features of the new frame, "
    "plane sweep and matching MLP, prior fusion, multi-scale fusion volumes), and the rest (image "
    "encoder, cost-volume encoder, decoder). Source matching features are cached as in an online "
    "pipeline unless --no-cache. Peak memory: RSS increase on the CPU, max allocated on CUDA. "
    "Without --config it times what `monoprior run` runs: the architecture of --weights (default: the "
    "shipped default weights run would pick) with that weights' prior (the shipped learned prior is the real one)."
)

TREE = True  # the command line is generated from BenchmarkCommand


@dataclass
class BenchmarkCommand:
    """``monoprior benchmark``'s options."""

    config: str | None = None
    """model preset (lite, paper) or a JSON file of ModelConfig fields (default: the architecture of --weights)"""
    ablation: Literal["base", "F", "FM", "FMV"] | None = None
    """Table 6 row with --config (default FMV, the full model)"""
    weights: Annotated[str | None, arg(metavar="W")] = None
    """time the architecture of these MPF weights (file or registered name) with their prior, as monoprior run
    uses them (default: the shipped default weights of run)"""
    prior: Annotated[str | None, arg(metavar="P")] = None
    """prior to time (default: that of the weights; fastdepth with --config)"""
    device: str = "cpu"
    """torch device, e.g. cpu or cuda:0"""
    threads: int | None = None
    """torch CPU threads"""
    repeats: int = 5
    """timed runs (median reported)"""
    warmup: int = 1
    """untimed warm-up runs"""
    prior_weights: Path | None = None
    """FastDepth .tflite for the prior timing"""
    cache: bool = True
    """cache source matching features as an online pipeline does (--no-cache: recompute them per keyframe)"""
    cost_volume_path: Literal["lean", "fast", "auto"] | None = None
    """override the config's cost-volume path"""
    model: Literal["mpf", "geometric"] = "mpf"
    """mpf: the network of --config/--ablation; geometric: the training-free estimator at that config's input size
    and sources"""
    compare: bool = False
    """with --model geometric: time it, the --config/--ablation network and the hybrid of both keyframe by keyframe in
    one process (interleaved, so load changes hit all alike) and print the ratios to the network"""
    json: bool = False
    """print one JSON object"""

    def validate(self) -> None:
        for key in ("repeats", "warmup", "threads"):
            v = getattr(self, key)
            if v is not None and v < 1:
                raise ConfigError(key, f"must be at least 1, got {v}")


def load_config(spec: str):
    """A preset name or a JSON file of ModelConfig fields (InputError on a bad file)."""
    from monoprior.io.errors import InputError
    from monoprior.model import PRESETS, config_from_dict, get_config

    if spec in PRESETS:
        return get_config(spec)
    path = Path(spec)
    if not path.is_file():
        raise InputError(path, f"not a preset ({', '.join(sorted(PRESETS))}) nor a config file")
    try:
        return config_from_dict(json.loads(path.read_text()))
    except (ValueError, json.JSONDecodeError) as e:
        raise InputError(path, str(e)) from None


def model_to_time(args, prior_weights: str | None):
    """``(ModelConfig, prior name, description)``: --config (+ --ablation), or the architecture of
    --weights, or of the weights ``monoprior run`` picks by default, with the prior they go with."""
    from monoprior.evaluation.weights_registry import registered_weights, resolve_run_defaults, resolve_weights
    from monoprior.io.errors import InputError
    from monoprior.model import load_weights, with_ablation

    if args.config is not None:
        if args.weights is not None:
            raise InputError(None, "--config and --weights go separately (the weights carry their architecture)")
        return with_ablation(load_config(args.config), args.ablation or "FMV"), args.prior, f"--config {args.config}"
    if args.ablation is not None:
        raise InputError(None, "--ablation needs --config (--weights carry their own)")
    spec, prior, _, _ = resolve_run_defaults(args.weights, args.prior, prior_weights)
    if spec is None:  # nothing installed: the preset run would fall back to
        return with_ablation(load_config("lite"), "FMV"), args.prior, "lite FMV (no shipped weights installed)"
    entry = registered_weights().get(str(spec))
    if prior is None and entry is not None:
        prior = (entry.meta or {}).get("prior")
    cfg = load_weights(resolve_weights(spec), device="cpu").cfg
    return cfg, prior, f"architecture of {spec}" + ("" if args.weights else " (run's default)")


def parse_argv(argv: list[str]) -> BenchmarkCommand:
    from monoprior.cli.tree import check_tree, parse

    return parse(BenchmarkCommand, argv, prog="monoprior benchmark", description=DESCRIPTION, check=check_tree)


def main(argv: list[str]) -> int:
    from dataclasses import replace

    from monoprior.cli.main import set_threads
    from monoprior.io.errors import InputError

    args = parse_argv(argv)
    set_threads(args.threads)
    import torch

    from monoprior.evaluation.benchmark import benchmark_model

    if args.prior_weights is not None and not args.prior_weights.is_file():
        raise InputError(args.prior_weights, "prior weights file not found")
    try:
        dev = torch.device(args.device)
    except RuntimeError as e:
        raise InputError(None, f"bad --device {args.device!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(None, f"--device {args.device}: CUDA is not available")
    pw = str(args.prior_weights) if args.prior_weights else None
    cfg, prior, source = model_to_time(args, pw)
    if args.cost_volume_path:
        cfg = replace(cfg, cost_volume_path=args.cost_volume_path)
    if args.model == "geometric":
        from monoprior.model.geometric import GeometricConfig

        gcfg = GeometricConfig(image_width=cfg.image_width, image_height=cfg.image_height, num_sources=cfg.num_sources)
        if args.compare:
            return _compare(gcfg, cfg, dev, args, pw, prior)
        cfg, source = gcfg, "the training-free geometric estimator"
    elif args.compare:
        raise InputError(None, "--compare needs --model geometric")
    res = benchmark_model(cfg, dev, repeats=args.repeats, warmup=args.warmup, prior_weights=pw, online=args.cache,
                          prior=prior)
    res["model_source"] = source
    if args.json:
        print(json.dumps(res))
        return 0
    lat = res["latency_s"]
    print(f"config {res['config']} ({res['image_size'][0]}x{res['image_size'][1]}, {res['num_depth_planes']} planes, "
          f"{res['num_sources']} sources, {res['image_encoder']}), ablation {res['ablation']}, device {res['device']}, "
          f"{res['threads']} threads, median of {res['repeats']}")
    print(f"model: {res['model_source']}; prior: {res['prior']}")
    print(f"  prior               {lat['prior'] * 1000:8.1f} ms")
    print(f"  cost volume+fusion  {lat['cost_volume_fusion'] * 1000:8.1f} ms")
    print(f"  rest                {lat['rest'] * 1000:8.1f} ms")
    print(f"  total               {lat['total'] * 1000:8.1f} ms per keyframe (process CPU time {res['cpu_time_s'] * 1000:.1f} ms)")
    print("  sections: " + ", ".join(f"{k} {v * 1000:.1f} ms" for k, v in res["sections_s"].items() if v))
    print(f"  peak memory         {res['peak_memory_mb']:8.0f} MB ({res['peak_memory_kind']})")
    sys.stdout.flush()
    return 0


def _compare(gcfg, cfg, dev, args, prior_weights, prior=None) -> int:
    """Geometric estimator, the network and the hybrid of both, interleaved in one process; prints
    all three and the ratios to the network."""
    import torch

    from monoprior.evaluation.benchmark import HybridTimed, interleaved_latency

    geo, net, hyb, hyb_far = interleaved_latency([gcfg, cfg, HybridTimed(cfg), HybridTimed(cfg, far=True)], dev,
                                                 repeats=args.repeats, warmup=args.warmup, prior_weights=prior_weights, prior=prior)

    def ratio_of(r):
        return {k: r["latency_s"][k] / max(net["latency_s"][k], 1e-12) for k in ("model", "total")}

    ratio = ratio_of(geo)
    res = {"device": str(dev), "threads": torch.get_num_threads(), "repeats": args.repeats, "geometric": geo, "network": net,
           "hybrid": hyb, "hybrid_far": hyb_far, "ratio_geometric_over_network": ratio, "ratio_hybrid_over_network": ratio_of(hyb),
           "ratio_hybrid_far_over_network": ratio_of(hyb_far)}
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"geometric vs {net['config']} {net['ablation']} ({cfg.image_width}x{cfg.image_height}, {cfg.num_sources} sources), "
          f"device {dev}, {res['threads']} threads, interleaved, median of {args.repeats}")
    print(f"prior: {net['prior']}")
    print(f"  {'':10s} {'model ms':>9s} {'total ms':>9s}  (total = model + prior)")
    for name, r in (("geometric", geo), (net["config"], net), ("hybrid", hyb), ("hybrid+far", hyb_far)):
        print(f"  {name:10s} {r['latency_s']['model'] * 1000:9.1f} {r['latency_s']['total'] * 1000:9.1f}")
    print(f"  geometric / network {ratio['model']:9.2f} {ratio['total']:9.2f}")
    for name in ("hybrid", "hybrid_far"):
        hr = res[f"ratio_{name}_over_network"]
        print(f"  {name.replace('_far', '+far') + ' / network':19s} {hr['model']:9.2f} {hr['total']:9.2f}")
    sys.stdout.flush()
    return 0
