"""LightningCLI configuration files, shipped as package data."""
