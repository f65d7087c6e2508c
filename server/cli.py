"""The `clasp` command line. Each command parses its options here and imports its implementation lazily, so
`clasp sim` and `clasp --help` never pay for importing torch."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import typer

app = typer.Typer(
    help="CLASP belief service: shape beliefs from vision and contact, served over HTTP and Zenoh.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks that print side-by-side timings measured in one run.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


DEVICE_OPTION = typer.Option("cpu", help="torch device: cpu, cuda[:N], or auto (cuda when a GPU is visible).")
THREADS_OPTION = typer.Option(
    1, min=0, help="torch intra-op threads (0: torch's default; 1 resists a shared, busy CPU)."
)


@contextmanager
def one_line_errors(command: str, *failures: type[Exception]) -> Iterator[None]:
    """A value or input file the command cannot use (exit 2), a path it cannot write (OSError: exit 1) or one of
    `failures` (how a run can fail: a server's error, exit 1) as one line on stderr, not a traceback;
    CLASP_DEBUG=1 keeps the traceback, for when the error is a bug's."""
    try:
        yield
    except (ValueError, OSError, *failures) as exc:
        if os.environ.get("CLASP_DEBUG", "") not in ("", "0"):
            raise
        typer.echo(f"{command}: {exc}", err=True)
        refused = isinstance(exc, ValueError | FileNotFoundError) and not isinstance(exc, failures)  # a missing input
        raise typer.Exit(2 if refused else 1) from None


@app.command()
def serve(
    host: str | None = typer.Option(None, help="HTTP bind address (env CLASP_HOST, default 127.0.0.1)"),
    port: int | None = typer.Option(None, help="HTTP port (env CLASP_PORT, default 8000)"),
    state_dir: str | None = typer.Option(
        None,
        help="where scenes are stored (env CLASP_STATE_DIR; default ./clasp-state, so name one for scenes to survive"
        " a restart from another directory)",
    ),
    models: list[str] | None = typer.Option(
        None, "--models", help="networks to load, repeatable or comma-separated (default: every shipped one)"
    ),
    weights_dir: str | None = typer.Option(
        None, help="load the networks from here, e.g. a clasp train --output (env CLASP_WEIGHTS_DIR; default: shipped)"
    ),
    zenoh_listen: list[str] | None = typer.Option(
        None, "--zenoh-listen", help="Zenoh listen endpoint, repeatable (default tcp/127.0.0.1:7447)"
    ),
    zenoh_connect: list[str] | None = typer.Option(None, "--zenoh-connect", help="Zenoh endpoint to connect to"),
    zenoh_config: str | None = typer.Option(None, "--zenoh-config", help="Zenoh JSON5 config file (flags override)"),
    zenoh: bool | None = typer.Option(None, "--zenoh/--no-zenoh", help="start the Zenoh bridge (default on)"),
    scouting: bool | None = typer.Option(None, "--scouting/--no-scouting", help="Zenoh multicast scouting (off)"),
    device: str | None = typer.Option(
        None, help="torch device: cpu, cuda[:N] or auto (cuda when a GPU is visible); env CLASP_DEVICE, default cpu"
    ),
    torch_threads: int | None = typer.Option(
        None,
        min=1,
        help="torch threads of each update (env CLASP_TORCH_THREADS; default: torch's, split among the"
        " concurrent updates)",
    ),
    log_level: str | None = typer.Option(None, help="log level (env CLASP_LOG_LEVEL, default info)"),
    ssl_certfile: str | None = typer.Option(
        None, "--ssl-certfile", help="serve HTTPS with this PEM certificate (chain); env CLASP_SSL_CERTFILE"
    ),
    ssl_keyfile: str | None = typer.Option(
        None, "--ssl-keyfile", help="its PEM private key, unless the certificate file holds it; env CLASP_SSL_KEYFILE"
    ),
) -> None:
    """Run the belief server (HTTP + Zenoh) in the foreground; settings come from CLASP_* env, then these flags."""
    import logging

    import uvicorn
    from pydantic import ValidationError

    from server.app import create_app, preflight
    from server.settings import Settings

    given = {
        "host": host,
        "port": port,
        "state_dir": state_dir,
        "models": ",".join(models) if models else None,
        "weights_dir": weights_dir,
        "zenoh_listen": ",".join(zenoh_listen) if zenoh_listen else None,
        "zenoh_connect": ",".join(zenoh_connect) if zenoh_connect else None,
        "zenoh_config": zenoh_config,
        "zenoh_enabled": zenoh,
        "zenoh_scouting": scouting,
        "device": device,
        "torch_threads": torch_threads,
        "log_level": log_level,
        "ssl_certfile": ssl_certfile,
        "ssl_keyfile": ssl_keyfile,
    }
    try:
        settings = Settings(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as exc:  # one line per bad setting, not a traceback
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())
        typer.echo(f"clasp serve: {problems}", err=True)
        raise typer.Exit(2) from None
    with one_line_errors("clasp serve"):  # a model, port, state dir or Zenoh setting it cannot use: now, not later
        preflight(settings)
    level = 5 if settings.log_level == "trace" else settings.log_level.upper()  # uvicorn's TRACE is below DEBUG
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        timeout_graceful_shutdown=10,
        ssl_certfile=settings.ssl_certfile,
        ssl_keyfile=settings.ssl_keyfile,
    )


@app.command()
def train(
    dataset: str = typer.Option(None, help="aab | mug (default aab; with --eval-only, the model's own)"),
    network: str = typer.Option("pssnet", help="pssnet | vae_gan"),
    config: str = typer.Option(
        "cpu",
        help="named config: tiny (tests), cpu_moments (shipped aab), cpu_surface (shipped mug), cpu (the narrow"
        " base of both), cpu_box_noise (tried on aab), cpu_surface_nobias / _wide (tried on mug),"
        " cpu_surface_overlap (shipped mug_overlap), paper (authors' width); VAE_GAN: cpu_lazy (shipped aab),"
        " cpu_lazy_surface (shipped mug), cpu_balanced (tried), cpu, tiny, paper",
    ),
    name: str = typer.Option(None, help="output name (default: the dataset, or <dataset>_vae_gan)"),
    voxel_size: float = typer.Option(
        0.01,
        help="metres per voxel the shapes are rasterised at (mug only: its sizes are drawn in cm; the model's JSON"
        " keeps it). The sensor noise stays 2 voxels",
    ),
    minutes: float = typer.Option(
        None, min=0.01, help="wall-clock budget; the learning-rate schedule follows elapsed time"
    ),
    steps: int = typer.Option(None, min=1, help="step budget instead of --minutes"),
    output: str = typer.Option(None, help="directory for <name>.safetensors + .json (default: server/weights)"),
    runs: str = typer.Option("runs", help="checkpoints go to <runs>/<name>/"),
    resume: bool = typer.Option(False, help="continue from <runs>/<name>/checkpoint.* with the same schedule"),
    init: str = typer.Option(
        None,
        help="start from a trained model's weights, e.g. server/weights/mug.safetensors (same --network and"
        " --config; new Adam state and schedule; its projection settings carry over)",
    ),
    batch_size: int = typer.Option(16, min=1, help="shapes per step"),
    lr: float = typer.Option(None, help="peak learning rate (default 2e-3 PSSNet, 1e-4 VAE_GAN generator)"),
    seed: int = typer.Option(0, min=0, help="weights, data and noise: the same seed trains the same weights"),
    threads: int = typer.Option(1, min=1, help="torch CPU threads"),
    bf16: bool = typer.Option(
        None,
        "--bf16/--no-bf16",
        help="bf16 autocast (default: only where the CPU computes bf16 in hardware; emulated, it is ~15x slower)",
    ),
    eval_shapes: int = typer.Option(1000, min=1, help="held-out shapes evaluated at the end (noise on, fixed seed)"),
    eval_only: bool = typer.Option(False, help="only recompute the held-out figures of <output>/<name> into its JSON"),
    force: bool = typer.Option(False, "--force", help="replace an existing <output>/<name> (a shipped model, say)"),
) -> None:
    """Train a shape-completion network and write safetensors + JSON."""
    import json

    from server.train import TrainArgs, evaluate_saved
    from server.train import train as run_training

    if eval_only:
        out = name or (dataset or "aab") + ("" if network == "pssnet" else f"_{network}")
        with one_line_errors("clasp train"):  # no such model, or a --dataset other than its own
            doc = evaluate_saved(out, dataset, output or TrainArgs().output, n=eval_shapes)
        typer.echo(json.dumps(doc["metrics"], indent=2))
        return
    dataset = dataset or "aab"
    if not 0 < voxel_size < 1:
        raise typer.BadParameter(f"{voxel_size}: metres per voxel, above 0 and below 1", param_hint="--voxel-size")
    if (minutes is None) == (steps is None):
        raise typer.BadParameter("give exactly one of --minutes or --steps")
    from server.data import DATASETS
    from server.nets import pssnet, vae_gan

    if dataset not in DATASETS:
        raise typer.BadParameter(f"one of {', '.join(DATASETS)}", param_hint="--dataset")
    if network not in ("pssnet", "vae_gan"):
        raise typer.BadParameter("pssnet or vae_gan", param_hint="--network")
    try:
        (vae_gan if network == "vae_gan" else pssnet).get_config(config)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--config") from None
    if init is not None and not (init.endswith(".safetensors") and Path(init).is_file()):
        raise typer.BadParameter(f"--init {init}: no such <dir>/<name>.safetensors")
    args = TrainArgs(
        dataset=dataset,
        network=network,
        config=config,
        voxel_size=voxel_size,
        name=name or (dataset if network == "pssnet" else f"{dataset}_{network}"),
        minutes=minutes,
        steps=steps,
        batch_size=batch_size,
        lr=lr if lr is not None else (2e-3 if network == "pssnet" else 1e-4),
        seed=seed,
        threads=threads,
        bf16=bf16,
        runs=runs,
        resume=resume,
        init=init,
        eval_boxes=eval_shapes,
    )
    if output is not None:
        args.output = output
    target = Path(args.output) / f"{args.name}.safetensors"
    if target.exists() and not force:  # refused before training, not found out after an hour of it
        raise typer.BadParameter(f"{target} exists; give another --name or --output, or --force to replace it")
    checkpoint = Path(runs) / args.name / "checkpoint.json"
    if resume and not checkpoint.exists():
        raise typer.BadParameter(f"no checkpoint {checkpoint} to resume (check --name and --runs)")
    if checkpoint.exists() and not (resume or force):
        raise typer.BadParameter(f"{checkpoint} holds a run: --resume to go on with it, or --force to start over")
    with one_line_errors("clasp train"):  # what the arguments ask cannot be done (--init, --resume, a voxel for aab)
        doc = run_training(args)
    typer.echo(f"wrote {args.output}/{args.name}.safetensors ({doc['steps']} steps, {doc['train_minutes']} min)")


@app.command()
def models(
    json_output: bool = typer.Option(False, "--json", help="print a JSON list instead of a table"),
    weights_dir: str = typer.Option(None, help="directory of *.safetensors + *.json (default: server/weights)"),
) -> None:
    """List the shipped, trained models."""
    import json

    from server.models import load_model, shipped_models

    d = Path(weights_dir) if weights_dir else None
    if d is not None and not d.is_dir():
        raise typer.BadParameter(f"{d} is not a directory", param_hint="--weights-dir")
    with one_line_errors("clasp models"):  # an unreadable model names its file
        rows = [load_model(n, d).summary() for n in shipped_models(d)]
    if json_output:
        typer.echo(json.dumps(rows, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="shipped shape models")
    for col in (
        "name",
        "network",
        "resolution",
        "voxel (cm)",
        "latent",
        "parameters",
        "IoU mean",
        "IoU best-of-10",
        "visible recall",
    ):
        table.add_column(col, no_wrap=True)  # a name is what a user types, a figure what the table is for

    def fmt(metrics: dict, key: str) -> str:
        v = metrics.get(key)
        return f"{v:.3f}" if isinstance(v, int | float) else "-"

    for r in rows:
        m = r["metrics"]
        table.add_row(
            r["name"],
            r["network"],
            str(r["resolution"]),
            f"{100 * r['voxel_size']:g}",
            str(r["latent_size"]),
            f"{r['parameters']:,}",
            fmt(m, "iou_mean_decode"),
            fmt(m, "iou_best_of_n"),
            fmt(m, "visible_recall"),
        )
    needed = Console(width=10_000).measure(table).maximum
    Console(width=max(Console().width, needed)).print(table)  # wider than the terminal rather than cut


MODEL_HELP = (
    "network of every object (default: aab for boxes, mug_overlap_7mm for mugs; multi: aab, mug_overlap_7mm for its"
    " mug)"
)
SENSOR_HELP = (
    "the robot's contact sensor: touch (PyBullet's surfaces meet, or a true voxel inside; the CHS takes every voxel"
    " overlapping the robot) | voxel (the paper's: a true voxel inside; the CHS takes the voxels inside the robot)"
)
OBJECT_MODEL_HELP = "ID=NETWORK: this object's own network (repeatable), e.g. mug=mug_vae_gan; others: the scene's"


def _sim_config(object_model: list[str] | None = None, **kw: object) -> object:
    from sim_driver.robot import SENSORS
    from sim_driver.runner import STRATEGIES, SimConfig
    from sim_driver.world import SCENES

    if kw["scene"] not in SCENES:
        raise typer.BadParameter(f"unknown scene {kw['scene']!r}; one of {', '.join(SCENES)}", param_hint="--scene")
    if kw["strategy"] not in STRATEGIES:
        raise typer.BadParameter(f"one of {', '.join(STRATEGIES)}", param_hint="--strategy")
    if kw.get("sensor", "touch") not in SENSORS:
        raise typer.BadParameter(f"one of {', '.join(SENSORS)}", param_hint="--sensor")
    from shared.limits import MAX_PARTICLES
    from shared.schemas import METHODS

    if kw.get("method", "clasp") not in METHODS:
        raise typer.BadParameter(f"one of {', '.join(METHODS)}", param_hint="--method")
    if int(kw.get("num_particles", 1)) > MAX_PARTICLES:  # the server's bound, said before a demo starts one
        raise typer.BadParameter(f"at most {MAX_PARTICLES}", param_hint="--particles")
    if kw.get("create_from", "grids") not in ("grids", "depth"):
        raise typer.BadParameter("grids or depth", param_hint="--create-from")
    pairs = [item.split("=", 1) for item in object_model or []]
    if any(len(p) != 2 or not p[0] or not p[1] for p in pairs):
        raise typer.BadParameter("each is ID=NETWORK, e.g. mug=mug", param_hint="--object-model")
    kw["model"] = kw.get("model") or None  # `--model=` (compose's empty default): the scene's own networks
    return SimConfig(**kw, object_models=dict(pairs) if pairs else None)


@app.command()
def sim(
    scene: str = typer.Option("shallow_box", help="shallow_box | deep_box | mug | pybullet_mug | multi"),
    seed: int = typer.Option(0, min=0, help="scene placement, camera noise and planner seed"),
    zenoh_connect: list[str] | None = typer.Option(
        None,
        "--zenoh-connect",
        help="Zenoh endpoint of the server, repeatable (default: the config file's, else tcp/127.0.0.1:7447)",
    ),
    zenoh_config: str | None = typer.Option(
        None,
        "--zenoh-config",
        envvar="ZENOH_CONFIG",
        help="Zenoh JSON5 config file (TLS, auth, client mode: deploy/zenoh/robot.json5); --zenoh-connect wins",
    ),
    zenoh_prefix: str = typer.Option(
        "clasp", "--zenoh-prefix", envvar="CLASP_ZENOH_PREFIX", help="first chunk of every key, as the server's"
    ),
    server: str | None = typer.Option(None, "--server", help="use HTTP at this URL instead of Zenoh"),
    token: str | None = typer.Option(
        None, "--token", envvar="CLASP_API_TOKEN", help="with --server: the server's API token (Bearer)"
    ),
    max_observations: int = typer.Option(5, min=0, help="motions (observations) after the vision-only step"),
    record: str | None = typer.Option(None, help="write the run as JSONL here (for exact replay)"),
    output: str | None = typer.Option(None, help="directory for summary.json and the PNGs"),
    strategy: str = typer.Option(
        "ig",
        help="ig (roadmap + information gain; ends once the hand is in every sampled goal region, the paper's task)"
        " | scripted (sweeps behind the seen face: sure to touch)",
    ),
    sensor: str = typer.Option("touch", help=SENSOR_HELP),
    model: str | None = typer.Option(None, help=MODEL_HELP),
    object_model: list[str] | None = typer.Option(None, "--object-model", help=OBJECT_MODEL_HELP),
    method: str = typer.Option("clasp", help="belief update method of the scene: clasp, or an ablation or baseline"),
    particles: int = typer.Option(100, min=1, help="particles of the scene"),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="the paper's depth noise on the camera image"),
    gui: bool = typer.Option(False, "--gui", help="open PyBullet's GUI instead of DIRECT"),
    create_from: str = typer.Option(
        "grids", help="grids (send each object's 2.5-D views) | depth (send the depth image; the server carves)"
    ),
) -> None:
    """Run the simulated KUKA iiwa against a running belief server, printing a row per observation."""

    from sim_driver.demo import run_sim

    config = _sim_config(
        scene=scene,
        seed=seed,
        model=model,
        object_model=object_model,
        method=method,
        num_particles=particles,
        max_observations=max_observations,
        strategy=strategy,
        sensor=sensor,
        noise=noise,
        gui=gui,
        create_from=create_from,
    )
    out = Path(output) if output else None
    rec = Path(record) if record else None
    from client import BeliefClient, ZenohBeliefClient
    from shared.errors import ClaspError  # TransportError included: the server is unreachable

    with one_line_errors("clasp sim", ClaspError):
        if server:
            with BeliefClient(server, token=token, timeout=300.0) as client:
                run_sim(config, client, out, rec, typer.echo)
            return
        with ZenohBeliefClient(
            connect=zenoh_connect or None, prefix=zenoh_prefix, timeout=300.0, config_file=zenoh_config
        ) as client:
            if not client.servers(wait=True):
                where = ", ".join(zenoh_connect) if zenoh_connect else zenoh_config or "tcp/127.0.0.1:7447"
                typer.echo(f"no CLASP server visible over Zenoh at {where} (key prefix {zenoh_prefix!r})", err=True)
                raise typer.Exit(1)
            run_sim(config, client, out, rec, typer.echo)


@app.command()
def demo(
    scene: str = typer.Option("shallow_box", help="shallow_box | deep_box | mug | pybullet_mug | multi"),
    output: str = typer.Option("out/demo", help="directory for summary.json, the PNGs, the record and logs"),
    seed: int = typer.Option(0, min=0, help="scene placement, camera noise and planner seed"),
    max_observations: int = typer.Option(4, min=0, help="motions after the vision-only step"),
    strategy: str = typer.Option("scripted", help="scripted (sweeps, default: quick and sure to touch) | ig"),
    model: str | None = typer.Option(None, help=MODEL_HELP),
    object_model: list[str] | None = typer.Option(None, "--object-model", help=OBJECT_MODEL_HELP),
    particles: int = typer.Option(30, min=1, help="particles of the scene (few, so it runs in minutes on a CPU)"),
) -> None:
    """Start a server and the simulated robot, and show the belief improving (table, summary.json, PNGs)."""

    from sim_driver.demo import demo as run_demo

    config = _sim_config(
        scene=scene,
        seed=seed,
        model=model,
        object_model=object_model,
        method="clasp",
        num_particles=particles,
        max_observations=max_observations,
        strategy=strategy,
        noise=True,
        gui=False,
    )
    from shared.errors import ClaspError

    with one_line_errors("clasp demo", RuntimeError, ClaspError):  # RuntimeError: its server did not come up
        run_demo(config, Path(output), typer.echo)


@app.command(name="eval")
def evaluate(
    scenes: list[str] | None = typer.Option(
        None, "--scenes", help="repeatable or comma-separated (default: all five; --quick: deep_box)"
    ),
    methods: list[str] | None = typer.Option(
        None, "--methods", help="engine methods and clasp_vae_gan (CLASP over VAE_GAN); default: every one"
    ),
    trials: int | None = typer.Option(None, help="trials per scene, seeds seed…seed+T-1 (default 5; --quick 1)"),
    particles: int | None = typer.Option(None, help="particles of each replayed belief (default 100; --quick 8)"),
    record_particles: int | None = typer.Option(None, help="particles while recording (default 10; --quick 5)"),
    observations: int | None = typer.Option(None, help="robot motions per trial (default 5; --quick 3)"),
    seed: int = typer.Option(0, min=0, help="seed of trial 0"),
    strategy: str = typer.Option(
        "ig+sweeps",
        help="recording: ig+sweeps (IG, then scripted sweeps once IG is done or has made 2 motions in a row without a"
        " contact) | ig | scripted",
    ),
    sensor: str = typer.Option("touch", help=SENSOR_HELP),
    jobs: int = typer.Option(1, help="worker processes, one trial each"),
    model: str | None = typer.Option(None, help="PSSNet for every scene instead of the per-scene table"),
    vae_gan_model: str | None = typer.Option(None, help="VAE_GAN for every scene instead of the table"),
    allow_untrained: bool = typer.Option(False, help="use the untrained tiny networks where weights are missing"),
    output: str = typer.Option("eval-output", help="directory for results.csv, the PNGs and RESULTS.md"),
    quick: bool = typer.Option(False, "--quick", help="deep_box, one trial, few particles, every method (CI)"),
    report_only: bool = typer.Option(False, help="only redraw the PNGs and RESULTS.md from OUTPUT's CSVs"),
    merge: list[str] | None = typer.Option(
        None, "--merge", help="with --report-only: first combine these runs (over different scenes) into OUTPUT"
    ),
    replication: list[str] | None = typer.Option(
        None,
        "--replication",
        help="with --report-only: runs of the same scenes on other seeds (--seed), whose verdicts RESULTS.md sets "
        "beside OUTPUT's",
    ),
    note: Path | None = typer.Option(
        None,
        "--note",
        exists=True,
        dir_okay=False,
        help="with --report-only: a Markdown file whose text RESULTS.md gives as the run's Discussion (kept in "
        "OUTPUT's run.json for later redraws)",
    ),
) -> None:
    """Reproduce the paper's evaluation: record with the simulated robot, replay every method and network.

    Each (scene, trial) is recorded once; every method then sees the same observations, as in the paper.

    Writes results.csv, boxplots, likelihood plots and RESULTS.md to --output.
    """
    import shlex
    import sys

    out = Path(output)
    if (merge or replication or note) and not report_only:
        raise typer.BadParameter("--merge, --replication and --note redraw a report: give --report-only too")
    if report_only:
        from server.eval.report import set_note, write_report
        from server.eval.run import merge_runs

        with one_line_errors("clasp eval"):
            if merge:
                merge_runs([Path(m) for m in merge], out)
            if note:
                set_note(out, note.read_text())
            typer.echo(f"wrote {write_report(out, replications=[Path(r) for r in replication or ()])}")
        return
    from dataclasses import replace

    from server.eval import EvalConfig, evaluate, quick_config

    def listed(values: list[str] | None) -> tuple[str, ...] | None:
        return tuple(x.strip() for v in values for x in v.split(",") if x.strip()) if values else None

    given = {
        "scenes": listed(scenes),
        "variants": listed(methods),
        "trials": trials,
        "particles": particles,
        "record_particles": record_particles,
        "observations": observations,
        "pssnet_model": model,
        "vae_gan_model": vae_gan_model,
    }
    with one_line_errors("clasp eval"):
        config = quick_config(**given) if quick else EvalConfig(**{k: v for k, v in given.items() if v is not None})
        config = replace(
            config,
            seed=seed,
            jobs=jobs,
            strategy=strategy,
            sensor=sensor,
            allow_untrained=config.allow_untrained or allow_untrained,
        )
        evaluate(config, out, typer.echo, command=shlex.join(["clasp", *sys.argv[1:]]))


def _progress(quiet: bool) -> Callable[[str], None] | None:
    """A bench's stages as lines on stderr, so a run of a minute is not silent; none with --json."""
    return None if quiet else lambda msg: typer.echo(msg, err=True)


@bench_app.command()
def projection(
    json_out: bool = typer.Option(False, "--json", help="Print the figures as one JSON object."),
    model: str = typer.Option("aab", help="Shipped model to project with (or tiny: untrained)."),
    particles: int = typer.Option(100, min=1, help="Particles in the standard update."),
    seed: int = typer.Option(0, min=0, help="Seed of the initial belief (the same for both backends)."),
    device: str = DEVICE_OPTION,
    threads: int = typer.Option(
        1, min=0, help="torch intra-op threads for both backends (0: torch's default; 1 resists a shared, busy CPU)."
    ),
    repeats: int = typer.Option(5, min=1, help="Batched runs, of which the median counts (the reference runs once)."),
) -> None:
    """Time one standard CLASP update on the reference and batched backends; FLOPs and fraction of sgemm peak."""
    import json

    from server.bench import format_projection, projection_bench

    with one_line_errors("clasp bench projection"):
        result = projection_bench(
            model,
            particles=particles,
            seed=seed,
            device=device,
            threads=threads,
            repeats=repeats,
            progress=_progress(json_out),
        )
    typer.echo(json.dumps(result) if json_out else format_projection(result))


@bench_app.command()
def decode(
    json_out: bool = typer.Option(False, "--json", help="Print the figures as one JSON object."),
    model: str = typer.Option("mug_overlap", help="Shipped model to decode."),
    particles: int = typer.Option(100, min=1, help="Particles decoded at once (the standard belief's prior draws)."),
    repeats: int = typer.Option(3, min=1, help="Timed repeats of each path; the median is reported."),
    seed: int = typer.Option(0, min=0, help="Seed of the particles."),
    device: str = DEVICE_OPTION,
    threads: int = typer.Option(1, min=0, help="torch intra-op threads (0: torch's default)."),
) -> None:
    """Time a projection step's decode: the sparse decode of the constrained voxels against the dense one.

    The dense decode is indexed at the same voxels; forward alone and forward + backward, and their ratio.
    """
    import json

    from server.bench import decode_bench, format_decode

    with one_line_errors("clasp bench decode"):
        result = decode_bench(
            model,
            particles=particles,
            repeats=repeats,
            seed=seed,
            device=device,
            threads=threads,
            progress=_progress(json_out),
        )
    typer.echo(json.dumps(result) if json_out else format_decode(result))


@bench_app.command()
def update(
    json_out: bool = typer.Option(False, "--json", help="Print the figures as one JSON object."),
    model: str = typer.Option("aab", help="Shipped model to project with (or tiny: untrained)."),
    particles: int = typer.Option(100, min=1, help="Particles of the belief."),
    objects: int = typer.Option(1, min=1, help="Copies of the box in one frame (2: the memory target's scene)."),
    repeats: int = typer.Option(5, min=1, help="Updates on fresh beliefs; timings are medians."),
    seed: int = typer.Option(0, min=0, help="Seed of the initial belief."),
    device: str = DEVICE_OPTION,
    threads: int = THREADS_OPTION,
) -> None:
    """Median wall time of the standard update, the first query after it, cached queries, and resident bytes."""
    import json

    from server.bench_update import format_update, update_bench

    with one_line_errors("clasp bench update"):
        result = update_bench(
            model, particles, objects, repeats, seed=seed, device=device, threads=threads, progress=_progress(json_out)
        )
    typer.echo(json.dumps(result) if json_out else format_update(result))


@bench_app.command()
def scaling(
    markdown: bool = typer.Option(
        False, "--markdown", help="Print the docs/PERFORMANCE.md table (also what prints without --json)."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print the figures as one JSON object."),
    model: str = typer.Option("aab", help="Shipped model of the particle and object rows."),
    particles: list[int] = typer.Option(
        [10, 100, 1000], min=1, help="Particle counts, repeatable (1000 takes ~a minute)."
    ),
    resolution: list[int] = typer.Option([32, 64], help="Grid sides, repeatable (untrained builds of the cpu config)."),
    objects: list[int] = typer.Option([1, 2, 4], min=1, help="Object counts, repeatable."),
    seed: int = typer.Option(0, min=0, help="Seed of every initial belief."),
    device: str = DEVICE_OPTION,
    threads: int = THREADS_OPTION,
) -> None:
    """How update and query costs grow with particles, resolution and objects (one axis at a time)."""
    import json
    import shlex
    import sys

    from server.bench_update import format_markdown, scaling_bench

    with one_line_errors("clasp bench scaling"):
        result = scaling_bench(
            model, particles, resolution, objects, seed=seed, device=device, threads=threads,
            progress=_progress(json_out and not markdown),
        )  # fmt: skip
    if json_out and not markdown:
        typer.echo(json.dumps(result))
    else:
        typer.echo(format_markdown(result, shlex.join(["clasp", *sys.argv[1:]])))


@bench_app.command()
def service(
    json_out: bool = typer.Option(False, "--json", help="Print the figures as one JSON object."),
    model: str = typer.Option("tiny", help="Model the bench scene uses (tiny needs no trained weights)."),
    particles: int = typer.Option(20, min=1, help="Particles of the bench scene."),
    requests: int = typer.Option(20, min=1, help="Timed requests per client in each cell."),
    concurrency: list[int] = typer.Option([1, 16], min=1, help="Concurrent clients, repeatable."),
    torch_threads: int | None = typer.Option(None, min=1, help="torch threads of the server under test."),
    device: str = DEVICE_OPTION,
) -> None:
    """Latency (p50/p99) of samples(n=10), likelihood and IG over HTTP and Zenoh, from 1 and 16 clients."""
    import json

    from server.bench_service import format_service, service_bench

    with one_line_errors("clasp bench service", RuntimeError):  # RuntimeError: its server did not come up
        result = service_bench(
            model=model,
            particles=particles,
            requests=requests,
            concurrency=concurrency,
            torch_threads=torch_threads,
            device=device,
            progress=_progress(json_out),
        )
    typer.echo(json.dumps(result) if json_out else format_service(result))


if __name__ == "__main__":
    app()
