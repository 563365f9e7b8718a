"""FLAME robot-client node hosting a Flower ClientApp; policies and ClientApps."""
