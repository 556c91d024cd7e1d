"""The browser app: a viser server around one simulation loop.

The only package that imports viser. `server.serve(args)` is what `ndst-app` runs; the
modules below it each do one job (input, scene, panels, plots, background jobs, the loop).
"""
