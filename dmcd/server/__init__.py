"""The command socket: newline-delimited JSON-RPC 2.0 (``protocol``, pure) and its server."""
