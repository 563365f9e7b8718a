"""Stock Flower ClientApps that robot clients can host (`client_app` parameter)."""
