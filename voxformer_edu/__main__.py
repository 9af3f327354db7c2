"""`python -m voxformer_edu` is the same as the `voxformer-edu` command."""

from voxformer_edu.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
