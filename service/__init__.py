"""lipsdf.service: the query service. The folder service/ installs under the ``lipsdf`` namespace."""

if __name__ != "lipsdf.service":
    raise ImportError(f"the folder service/ installs as 'lipsdf.service': use `import lipsdf.service`, not `import {__name__}`")
