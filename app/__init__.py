"""The playground application: wires scenes and policies to the CLI and the Viser UI.

`app` is the only package that imports viser.
"""
