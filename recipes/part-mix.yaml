# Part-wise control: keep one head and swap, resample or calm single parts.
# Run: facegen sample recipes/part-mix.yaml        Schema: docs/recipes.md
version: 1
out: ../out/part-mix
seed: 0
faces:
  - name: donor
    base: {seed: 11}
  - name: original
    base: {seed: 3}
  - name: donor-nose
    base: {seed: 3}
    parts:
      nose: {from: donor}          # the nose of the face named 'donor' above
  - name: new-mouth
    base: {seed: 3}
    parts:
      mouth: {resample: true}      # a fresh mouth, drawn from (seed, item)
  - name: average-chin
    base: {seed: 3}
    parts:
      chin: {temperature: 0}       # the chin at the prior mean
    texture: {seed: 3, index: 0}   # the same albedo as 'original'
