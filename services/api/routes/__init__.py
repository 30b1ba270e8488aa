"""The API's routers, one module per domain; ``create_app`` mounts them under ``/v1``."""
