"""Hair as geometry: hair cards grown from the scalp of a complete head (docs/assets-format.md, Hair).

``styles`` (the styles, their frequencies, the draw, a recipe's HairSetting; light: the recipe
parser reads it), ``cards`` (the fixed card topology of a style, their growth on a head's skin,
the exact skin-depth check), ``strands`` (the painted strand map), ``dress`` (the colour, the
material, the morph-target follow matrix, a head with its cards appended).
"""
