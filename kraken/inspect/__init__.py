"""What `kraken inspect` reports about a pipeline output, as plain dicts (numpy, stdlib, zstandard).

    from kraken.inspect import Output, ls_report, show_report
    out = Output("data/shards")
    ls_report(out)["shards"][0]["status"]       # "ok", "missing", "size differs", ...
    show_report(out, "637f20cafde22ff8")["agents"][0]

Drawing (`kraken.inspect.draw`, OpenCV) and checking (`kraken.inspect.check`) are separate
modules, imported only by the verbs that need them, so `ls` and `show` stay light.
"""

from kraken.inspect.output import Output, iter_tar_members
from kraken.inspect.reports import ls_report, show_report, stats_report

__all__ = ["Output", "iter_tar_members", "ls_report", "show_report", "stats_report"]
