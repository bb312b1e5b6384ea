"""`python -m facegen` (and `torchrun -m facegen`): the facegen command line."""

from .commands import main

if __name__ == "__main__":
    main()
