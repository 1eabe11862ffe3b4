"""Contact annotation in the browser: review and correct the proposed fingertip contacts.

`serve(store)` runs a local web page (127.0.0.1 unless told otherwise) listing the episodes with a
contact proposal; saving writes a new `contact_annotate` artifact (origin manual) derived from the
proposal. `export_labels` / `import_labels` move labels in and out as CSV or JSON intervals.
"""

from __future__ import annotations

__all__ = ["Annotator", "make_server", "serve", "export_labels", "import_labels"]


def __getattr__(name: str):  # lazy: `import dppipe.annotate` stays cheap for the CLI
    if name in ("make_server", "serve"):
        from dppipe.annotate import server

        return getattr(server, name)
    if name in ("Annotator", "export_labels", "import_labels"):
        from dppipe.annotate import data

        return getattr(data, name)
    raise AttributeError(f"module 'dppipe.annotate' has no attribute '{name}'")
