"""Installs the project's ROS 2 message definitions (schemas/ros2/<pkg>/msg/<Name>.msg)
where zenoh-ros2-sdk looks for them first, so that it never tries to git-clone the ROS 2
message repositories (which fails offline):

    .venv/bin/python tests/tools/install_ros2_msgs.py schemas/ros2

zenoh_ros2_sdk/message_registry.py reads `<site-packages>/messages/<pkg>/msg/<Name>.msg`
(`Path(zenoh_ros2_sdk.__file__).parent.parent / "messages"`, the top-level `messages`
package the SDK's wheel installs beside itself) and only when a file is missing there
falls back to cloning into ~/.cache/zenoh_ros2_sdk. The SDK is located with importlib
without importing it (its import needs a git executable unless GIT_PYTHON_REFRESH=quiet).
Idempotent: a file already there with the same bytes is left alone. Run it with the
Python of the venv that has the SDK.
"""
import importlib.util
import sys
from pathlib import Path


def sdk_messages_dir() -> Path:
    spec = importlib.util.find_spec("zenoh_ros2_sdk")
    if spec is None or not spec.origin:
        raise SystemExit(
            f"install_ros2_msgs: error: zenoh_ros2_sdk is not installed for {sys.executable} "
            "(pip install -r tests/tools/requirements.txt)"
        )
    # Same expression as MessageRegistry.__init__ in message_registry.py.
    return Path(spec.origin).resolve().parent.parent / "messages"


def main(argv) -> int:
    if len(argv) != 2 or argv[1] in ("-h", "--help"):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    src = Path(argv[1])
    files = sorted(src.glob("*/msg/*.msg"))
    if not src.is_dir() or not files:
        print(f"install_ros2_msgs: error: no <pkg>/msg/<Name>.msg under {src}", file=sys.stderr)
        return 1
    dest = sdk_messages_dir()
    copied = same = 0
    for f in files:
        rel = f.relative_to(src)
        target = dest / rel
        data = f.read_bytes()
        if target.is_file() and target.read_bytes() == data:
            same += 1
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(target)
        copied += 1
    print(f"install_ros2_msgs: {copied} copied, {same} already there, into {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
