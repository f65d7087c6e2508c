"""The `clasp` command line. Each command parses its options here and imports its implementation lazily, so
`clasp sim` and `clasp --help` never pay for importing torch."""

from __future__ import annotations

import typer

app = typer.Typer(
    help="CLASP belief service: shape beliefs from vision and contact, served over HTTP and Zenoh.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks that print side-by-side timings measured in one run.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


def _not_yet(what: str) -> None:
    typer.echo(f"`clasp {what}` is not built yet; see the open issues.", err=True)
    raise typer.Exit(2)


@app.command()
def serve() -> None:
    """Run the belief server (HTTP + Zenoh) in the foreground."""
    _not_yet("serve")


@app.command()
def train() -> None:
    """Train a shape-completion network and write safetensors + JSON."""
    _not_yet("train")


@app.command()
def models() -> None:
    """List the shipped, trained models."""
    _not_yet("models")


@app.command()
def sim() -> None:
    """Run the simulated KUKA iiwa against a belief server."""
    _not_yet("sim")


@app.command()
def demo() -> None:
    """Start a server and the simulated robot, and show the belief improving."""
    _not_yet("demo")


@app.command(name="eval")
def evaluate() -> None:
    """Reproduce the paper's evaluation: record with the sim, replay every method."""
    _not_yet("eval")


@bench_app.command()
def projection() -> None:
    """Time one standard CLASP update on the reference and batched backends."""
    _not_yet("bench projection")


@bench_app.command()
def service() -> None:
    """Latency of the service's queries over HTTP and Zenoh."""
    _not_yet("bench service")


if __name__ == "__main__":
    app()
