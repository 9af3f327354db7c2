"""Command line: `voxformer-edu {demo,synth,evaluate}`."""

import argparse


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="voxformer-edu", description=__doc__)
    parser.add_subparsers(dest="command", required=True)
    parser.parse_args(argv)
    return 0
