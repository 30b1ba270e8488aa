"""Services: the local and cluster coordinator, the CLI and (later) the REST API."""
