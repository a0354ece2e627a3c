"""What both stations stand on: DMP math, frames, the MuJoCo scene and its simulation, the scripted
operator, and the wire contract (messages, codec, keys, Zenoh config). Nothing here knows about stations
or daemons."""
