"""Build tools for the models the service runs: provisioning from the npm package,
conversion, the exporters and INT8 quantisation (``mohe models fetch``). Nothing here runs
on the request path."""
