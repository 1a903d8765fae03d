"""The `exo-train` command line."""
import argparse


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="exo-train", description=__doc__)
    p.parse_args(argv)
    return 0
