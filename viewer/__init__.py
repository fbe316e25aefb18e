"""sutm.viewer: the viser web app replaying a run from its MCAP file (never imports sutm.stages).

    from sutm.viewer import serve
    server = serve("runs/x/x.mcap", host="127.0.0.1", port=8080, block=False)

Modules: mcap_reader (load_run -> RunData, RunFileError), app (ViewerApp, serve_app, serve),
geometry (numpy meshes), browser (headless Chromium helpers), screenshot (PNG of the viewer).
"""

__all__ = ["serve", "serve_app", "load_run", "RunFileError", "ViewerError"]


def __getattr__(name):  # lazy: importing the reader alone does not start viser
    if name in ("serve", "serve_app"):
        from . import app
        return getattr(app, name)
    if name in ("load_run", "RunFileError", "ViewerError"):
        from . import mcap_reader
        return getattr(mcap_reader, name)
    raise AttributeError(name)
