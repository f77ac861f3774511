"""``gcs-service sitl`` (being written)."""
import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    pass


def command(args: argparse.Namespace) -> int:
    return 0
