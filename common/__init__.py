"""What both stations stand on: DMP math, frames, the MuJoCo scene and its simulation, the scripted
operator, and (later) the wire contract. Nothing here knows about stations or daemons."""
