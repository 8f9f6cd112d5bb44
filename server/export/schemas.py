"""Export: the media types of the file answers (the tables themselves are described in
``server.export.codebook``)."""

ZIP = {"application/zip": {"schema": {"type": "string", "format": "binary"}}}
CSV = {"text/csv": {"schema": {"type": "string"}}}
