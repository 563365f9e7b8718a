"""Flower ServerApps the aggregator node can host (`server_app` parameter)."""
