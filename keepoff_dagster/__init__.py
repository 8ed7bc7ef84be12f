"""keepoff: permissible driving routes from radar, with weak audio supervision."""

__version__ = "0.1.0"
