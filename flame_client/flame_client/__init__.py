"""FLAME robot-client node hosting a Flower ClientApp, the demo recorder, and the BC and toy ClientApps."""
