# A crowd of random textured heads, with a little more variety in the nose and ears.
# Run: facegen sample recipes/crowd.yaml [--shard K/N] [--resume] [--jobs 2]     Schema: docs/recipes.md
version: 1
out: ../out/crowd                  # relative to this file
seed: 7                            # head k is always the same head for seed 7
formats: [obj, glb]
textures: {enabled: true, resolution: 1024}
random:
  count: 100
  temperature: 1.0
  parts:
    nose: {temperature: 1.3}
    ears: {temperature: 1.3}
