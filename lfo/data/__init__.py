"""Datasets: reacher video generation and storage, episodes, DataModules."""
