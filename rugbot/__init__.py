"""RugBot companion.

Importing the package picks MuJoCo's OpenGL backend (:func:`rugbot.gl.headless`: OSMesa unless the
environment names another), so every module that imports mujoco, whichever is imported first in a
process or a notebook, renders headless.
"""
from rugbot.gl import headless

headless()
