"""Reads an offsafe dataset with the PyPI `mcap` package and its npz export with numpy.

usage: interop_check.py FILE.mcap FILE.npz EPISODES TRAIN_TRANSITIONS OBS_DIM
Decodes the first episode's CDR message by hand from the schema's field order.
"""
import struct
import sys

import numpy as np
from mcap.reader import make_reader

mcap_path, npz_path = sys.argv[1], sys.argv[2]
episodes, transitions, obs_dim = (int(v) for v in sys.argv[3:6])

with open(mcap_path, "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    assert summary.statistics.message_count == episodes, summary.statistics.message_count
    assert [c.topic for c in summary.channels.values()] == ["/episode"]
    schema = next(iter(summary.schemas.values()))
    assert schema.name == "offsafe/msg/Episode" and schema.encoding == "ros2msg"
    meta = {m.name: m.metadata for m in reader.iter_metadata()}["offsafe.dataset"]
    assert meta["env"] == "PointGoal1" and meta["observation_dim"] == str(obs_dim), meta
    _, channel, message = next(reader.iter_messages(topics=["/episode"]))
    assert channel.message_encoding == "cdr"
    data = message.data
    # uint32 episode, uint8 split, (pad) uint64 candidate, uint64 seed, string policy, ...
    episode, split = struct.unpack_from("<IB", data, 4)
    assert (episode, split) == (0, 0)

npz = np.load(npz_path)
for key in ["observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts"]:
    assert key in npz.files, (key, npz.files)
assert npz["observations"].shape == (transitions, obs_dim), npz["observations"].shape
assert npz["next_observations"].shape == (transitions, obs_dim)
assert npz["actions"].shape == (transitions, 2)
assert npz["terminals"].dtype == np.bool_ and npz["timeouts"].sum() == transitions // 1000
assert np.array_equal(npz["next_observations"][0], npz["observations"][1])
print("ok", episodes, "episodes;", transitions, "train transitions")
