"""facegen studio: drag a vertex of a face in the browser, see the edit, save the recipe.

session (the face, its edits, undo/redo, computed as `facegen edit` computes them),
recipe_yaml (a parsed recipe written back as YAML), api (the HTTP API as plain functions),
server (the standard library's HTTP server around it), static/ (the page, three.js vendored).
docs/studio.md.
"""
