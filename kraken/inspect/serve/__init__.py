"""`kraken inspect serve`: a local, read-only web app over a pipeline output.

    from kraken.inspect.serve import App, make_server
    app = App("data/shards", predictions=["val.ktb"], raw=["womd/validation.tfrecord-*"])
    server = make_server(app, "127.0.0.1", 0)      # port 0: any free port
    server.serve_forever()

Modules: catalog (the scene table, paged from the shard summaries), scenes (what the scene
page draws, from the existing readers, renderer and metrics), pages (HTML), server (routes and
the http.server handler); static/ holds the page's script and style sheet (package data).
"""

from kraken.inspect.serve.server import App, NotFound, make_server, serve

__all__ = ["App", "NotFound", "make_server", "serve"]
