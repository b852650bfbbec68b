"""`kraken inspect serve OUTPUT`: look at a pipeline output in the browser (local, read-only).

Examples:
  kraken inspect serve data/shards                      # then open http://127.0.0.1:8000/
  kraken inspect serve data/shards --predictions val.ktb cv.ktb --port 8080
  kraken inspect serve data/shards --raw 'data/sample/*.tfrecord-*'    # adds the time slider

Pages: the run and its shards with a paged, sortable, filterable scene table; each scene's
raster channels as layers (the colours of `inspect render`), agents, trajectories, predicted
modes with minADE / minFDE / miss per agent; the dead letters by kind; the stats as
histograms. Binds 127.0.0.1 unless --host says otherwise; serves nothing outside OUTPUT and
the files named here.
"""

from __future__ import annotations

from kraken.errors import UserError

__all__ = ["add_parser", "run"]


def add_parser(verbs) -> None:
    p = verbs.add_parser("serve", help="look at an output in the browser", description=__doc__.splitlines()[0])
    p.add_argument("output", metavar="OUTPUT", help="pipeline output folder")
    p.add_argument(
        "--predictions",
        action="extend",
        nargs="+",
        default=[],
        metavar="FILE",
        help="prediction files (.ktb) to overlay: one, or two side by side (model vs baseline)",
    )
    p.add_argument(
        "--raw",
        action="extend",
        nargs="+",
        default=[],
        metavar="GLOB",
        help="the raw TFRecords the output was made from (globs or files): adds a time slider over each record's steps",
    )
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 picks a free one)")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1, this machine only; 0.0.0.0 exposes the data to the network)",
    )


def run(args) -> int:
    from kraken.inspect.serve import App, serve

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port should be in 0..65535, got {args.port}")
    app = App(args.output, predictions=args.predictions, raw=args.raw)
    try:
        serve(app, args.host, args.port)
    except OSError as err:
        raise UserError(f"--host {args.host} --port {args.port}: cannot listen there ({err.strerror or err})") from None
    return 0
