"""A server of the QTM real-time protocol (docs/qtm-rt.md) over the daemon's stream, so that the clients written
for Qualisys Track Manager (QTM Connect for Unity, Unreal, MotionBuilder and Maya; the C++, .NET, JavaScript and
Python SDKs; ROS 2 through libmotioncapture or mocap4r2) read mocapd unchanged: :mod:`.packets` is the binary
encoding, :mod:`.parameters` the XML settings, :mod:`.server` the TCP/UDP server, :func:`run` the bridge's process.
"""

from .bridge import run

__all__ = ["run"]
