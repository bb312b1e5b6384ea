# Nightly crowd: the recipe's heads in N shards on N runners, then one merged folder and report.
# Each shard's items depend only on (recipe seed, index), so the union equals a single run byte for
# byte (same hardware class and torch build). Re-running a failed shard with --resume redoes only
# the items whose manifest lines do not verify.
name: nightly-crowd
on:
  schedule:
    - cron: "0 2 * * *"
  workflow_dispatch:
    inputs:
      count:
        description: "random heads"
        default: "1000"

env:
  RECIPE: recipes/crowd.yaml
  COUNT: ${{ github.event.inputs.count || '1000' }}
  SHARDS: 4

jobs:
  shard:
    runs-on: ubuntu-latest
    strategy:
      fail-fast: false
      matrix:
        shard: [1, 2, 3, 4]
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install (CPU torch first, then facegen)
        run: |
          sudo apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri
          pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
          pip install -e .
      - name: Make shard ${{ matrix.shard }} of ${{ env.SHARDS }}
        run: |
          facegen sample "$RECIPE" --count "$COUNT" --out crowd \
            --shard ${{ matrix.shard }}/${{ env.SHARDS }} --jobs 2
      - uses: actions/upload-artifact@v4
        if: always()   # a shard with failed items (exit 1) still uploads what it made
        with:
          name: crowd-shard-${{ matrix.shard }}
          path: crowd/
          retention-days: 7

  merge:
    needs: shard
    if: always()
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - run: |
          pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
          pip install -e .
      - uses: actions/download-artifact@v4
        with:
          pattern: crowd-shard-*
          path: crowd
          merge-multiple: true   # asset folders, manifest/shard-K-of-N.jsonl and logs/ do not collide
      - name: Merge the manifests and write the report (exit 1 if any head is missing)
        run: facegen report crowd
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: crowd
          path: crowd/
          retention-days: 7

  # Kill-and-resume soak (docs/batch.md, "The soak test"): 200 heads, SIGKILL at random moments,
  # resumed until done; every file byte-identical to an uninterrupted run.
  soak:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install (CPU torch first, then facegen and the test tools)
        run: |
          sudo apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri
          pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
          pip install -e '.[test]'
      - name: Soak test (selected with -m soak; the plain pytest deselects it)
        run: python -m pytest -m soak tests/test_soak.py -s
