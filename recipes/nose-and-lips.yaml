# Local edits on two random heads: drag a vertex (or a mirrored pair) and only its part moves.
# Run: facegen edit recipes/nose-and-lips.yaml        Schema: docs/editing.md
version: 1
out: ../out/nose-and-lips          # relative to this file
options:                           # defaults for every edit (docs/editing.md; `solver: adam` for the thesis's optimizer)
  w_reg: 3
faces:
  - name: head-3
    base: {seed: 3}                # face 0 of `facegen sample --seed 3`
    edits:
      - name: wider nose
        handles:
          - {vertex: nostril_left_outer, displacement: [3, 0, 0], symmetric: true}
      - name: longer nose tip
        handles:
          - {vertex: nose_tip, displacement: [0, -1, 4]}
      - name: fuller lower lip
        handles:
          - {vertex: lip_lower_middle, displacement: [0, -2, 3]}
  - name: head-7
    base: {seed: 0, index: 7}      # face 7 of `facegen sample --seed 0`
    edits:
      - name: wider mouth
        handles:
          - {vertex: mouth_corner_left, displacement: [4, 0, 0], symmetric: true}
      - name: stronger chin
        handles:
          - {vertex: chin, displacement: [0, -3, 4]}
      - name: ears out
        handles:
          - {vertex: 10585, displacement: [5, 0, 0], symmetric: true}   # middle of the left outer ear
