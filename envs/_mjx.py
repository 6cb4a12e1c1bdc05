"""MuJoCo's MJX, imported once for the package, without the notice it prints when its optional warp
backend is not installed: this project never uses warp, so a user cannot act on it. Any other line
the import prints (a warp that is installed but broken, say) is passed on."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()) as _printed:
    from mujoco import mjx  # noqa: F401

for _line in _printed.getvalue().splitlines():
    if "No module named 'warp'" not in _line:
        print(_line)
