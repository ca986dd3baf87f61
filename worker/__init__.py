"""lipsdf.worker: the fit worker. The folder worker/ installs under the ``lipsdf`` namespace."""

if __name__ != "lipsdf.worker":
    raise ImportError(f"the folder worker/ installs as 'lipsdf.worker': use `import lipsdf.worker`, not `import {__name__}`")
