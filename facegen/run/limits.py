"""The bounds a recipe and the command line are checked against before any work (docs/recipes.md).

Plain numbers with no imports, so `facegen sample --help` shows them without loading anything.
"""

MAX_RANDOM_COUNT = 1_000_000  # random heads in one recipe: run.json lists every id (~20 MB at the limit)
MAX_RESOLUTION = 8192  # albedo px per UDIM tile: a 8192 x 16384 atlas is 400 MB of RGB a head
MAX_SEED = 2**63 - 1  # seeds and indices: at most 19 digits in an asset id
MAX_ITERATIONS = 10_000  # optimizer iterations per edit: about a minute an edit on a laptop core
MAX_RECIPE_BYTES = 1_000_000  # the recipe file
MAX_RECIPE_NODES = 100_000  # keys, values and list items, aliases expanded (about 10,000 listed faces)
MAX_RECIPE_DEPTH = 50  # nesting levels (a recipe needs 9)
