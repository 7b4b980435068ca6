"""Online sequence search: the frames each sequence id has sent this router, for the SearchFrame rpc.

A frame is answered at once by a sequence search (the shards' ordinary one, vpr.sequence) over the frames
of its sequence that this router holds up to it: the last HELD_FRAMES. For a sequence of up to that many
frames the answer equals the batch search over the whole sequence (tests/router/test_router_sequence.py);
beyond, the place contrast's column statistics and the speed memory come from the held frames only (and,
past the full-matrix cap, lines carried from before them are lost). Each frame costs a search of the held
frames: the shards stay stateless, so a frame may go to any replica of a city.

The state lives in this router replica. A client sends a sequence's frames to one router (pin by sequence
id when balancing); a frame resent (a retry on another channel) replaces itself, and a replica that lacks
the frames before one answers with the consecutive frames it holds, saying how many (`frames_used`).
At most MAX_SEQUENCES sequences are held, the least recently used dropped first, and one idle for IDLE_S
is forgotten: at most MAX_SEQUENCES × HELD_FRAMES × 5 KB for 1280-d descriptors (200 MB).
"""

from __future__ import annotations

import re
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from vpr.errors import InputError
from vpr.v1 import router_pb2

MAX_SEQUENCES = 200
HELD_FRAMES = 200
IDLE_S = 300.0
SEQUENCE_ID = re.compile(r"^[\x21-\x7e]{1,128}$")  # printable ASCII, no spaces


@dataclass
class _Held:
    options: bytes  # the frame request without its descriptor: the same for every frame of the sequence
    frames: dict[int, bytes] = field(default_factory=dict)  # frame index -> descriptor row (little-endian f4)
    # frame index -> its thumbnail (vpr.pixels), b"" when the frame came without one
    thumbnails: dict[int, bytes] = field(default_factory=dict)
    last_used: float = 0.0


def options_of(search: router_pb2.RouterSearchRequest) -> bytes:
    """The request's options, its descriptor and thumbnail left out, as comparable bytes."""
    copy = router_pb2.RouterSearchRequest()
    copy.CopyFrom(search)
    copy.queries.data = b""
    copy.sequence.thumbnails = b""
    return copy.SerializeToString(deterministic=True)


class SequenceFrames:
    def __init__(self, max_sequences: int = MAX_SEQUENCES, idle_s: float = IDLE_S, clock=time.monotonic):
        self.max_sequences, self.idle_s, self.clock = max_sequences, idle_s, clock
        self._held: OrderedDict[str, _Held] = OrderedDict()

    def __len__(self) -> int:
        return len(self._held)

    def add(self, request: router_pb2.SequenceFrameRequest) -> list[bytes]:
        """Keep this frame; the descriptor rows of the consecutive frames held up to it, oldest first (at
        most HELD_FRAMES). InputError names a bad sequence id, or options that changed mid-sequence."""
        if not SEQUENCE_ID.match(request.sequence_id):
            raise InputError("a sequence id is 1 to 128 printable ASCII characters, no spaces", field="sequence_id")
        search = request.search
        if not search.HasField("sequence"):
            raise InputError("a frame's search must carry the sequence options", field="sequence")
        if search.queries.count != 1:
            raise InputError(f"{search.queries.count} queries in a frame; send one frame at a time", field="queries")
        if search.HasField("rerank"):
            # Each frame searches every held frame again: verifying them all would cost up to HELD_FRAMES
            # re-rankings per frame.
            raise InputError(
                "online sequence search does not re-rank; send the frames as one sequence search to re-rank them",
                field="rerank",
            )
        now = self.clock()
        self._forget_idle(now)
        options = options_of(search)
        held = self._held.get(request.sequence_id)
        if held is None:
            held = self._held[request.sequence_id] = _Held(options)
            while len(self._held) > self.max_sequences:
                self._held.popitem(last=False)
        elif held.options != options:
            raise InputError(
                f"frame {request.frame} of sequence {request.sequence_id!r} carries other options than its "
                "earlier frames; start a new sequence id",
                field="sequence_id",
            )
        self._held.move_to_end(request.sequence_id)
        held.last_used = now
        held.frames[request.frame] = bytes(search.queries.data)
        held.thumbnails[request.frame] = bytes(search.sequence.thumbnails)
        keep = HELD_FRAMES
        for old in [f for f in held.frames if f + keep <= max(held.frames)]:
            del held.frames[old]
            del held.thumbnails[old]
        rows = []
        for frame in range(request.frame, max(-1, request.frame - keep), -1):
            if frame not in held.frames:
                break
            rows.append(held.frames[frame])
        return rows[::-1]

    def thumbnails(self, request: router_pb2.SequenceFrameRequest, count: int) -> bytes:
        """The thumbnails of the `count` frames up to this one (the rows `add` returned), joined in frame
        order; b"" unless every one of them came with one (the search then compares descriptors only)."""
        held = self._held[request.sequence_id]
        parts = [held.thumbnails[frame] for frame in range(request.frame - count + 1, request.frame + 1)]
        return b"".join(parts) if all(parts) else b""

    def _forget_idle(self, now: float) -> None:
        while self._held:
            sequence_id, held = next(iter(self._held.items()))
            if now - held.last_used < self.idle_s:
                return
            del self._held[sequence_id]
