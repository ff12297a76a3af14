"""On PYTHONPATH, makes `import av` fail as on the GPU device (PyAV is not in its bundle), for the
CPU rehearsal of scripts/device_check.sh (DEVICE_CHECK_HIDE_AV=1)."""

import importlib.abc
import sys


class _NoPyAV(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "av" or name.startswith("av."):
            raise ModuleNotFoundError("No module named 'av' (hidden: DEVICE_CHECK_HIDE_AV=1)", name="av")
        return None


sys.meta_path.insert(0, _NoPyAV())
