"""Every bound the wire contract enforces, in one place, so the schemas, the server and the docs agree.

The bounds exist so that one request cannot take the server down (memory, minutes of projection) and so that a
client learns at once, with a stable code, that it asked for too much. Counts beyond a limit are rejected with
``InvalidInput`` code "too_large_request"; a body over the byte limit is ``PayloadTooLarge``.

=============================  =========  =====================================================================
name                           value      bounds
=============================  =========  =====================================================================
MIN_GRID_AXIS / MAX_GRID_AXIS  1 / 256    each axis of a VoxelGrid shape (the networks use 64)
MAX_INDICES                    2**21      entries of a VoxelGrid's ``indices`` list (a full 128³ block)
MAX_POINTS                     1,000,000  points in one PointSet (a 64³ grid's centres are 262,144)
MAX_POINT_SETS                 1,024      ``free`` point sets per Observation
MAX_CONTACTS                   256        contacts of a scene, over all its observations (each is kept for good:
                                          a packed grid per object, and every later update reads them all)
MAX_CANDIDATES                 256        candidates per information-gain request
MAX_WAYPOINTS                  256        waypoints per candidate
MAX_OBJECTS                    16         objects per scene (creation and likelihood requests)
MAX_PARTICLES                  1,000      num_particles of a scene
MAX_SAMPLES                    1,000      n of a samples request
MAX_IMAGE_SIDE                 4,096      width and height of a depth image
MAX_ID_LENGTH                  64         characters of a scene id (charset in shared.keys)
MAX_NAME_LENGTH                128        characters of an object id, candidate id, model or method name
MAX_SEQ                        2**63 - 1  observation seq (stored as int64)
MAX_SEED                       2**63 - 1  scene seed
DEFAULT_MAX_BODY_BYTES         64 MiB     request body (the server's setting; DESIGN §4); a samples reply's shapes too
=============================  =========  =====================================================================
"""

from __future__ import annotations

MIN_GRID_AXIS = 1
MAX_GRID_AXIS = 256
MAX_INDICES = 2**21
MAX_POINTS = 1_000_000
MAX_POINT_SETS = 1024
MAX_CONTACTS = 256
MAX_CANDIDATES = 256
MAX_WAYPOINTS = 256
MAX_OBJECTS = 16
MAX_PARTICLES = 1000
MAX_SAMPLES = 1000
MAX_IMAGE_SIDE = 4096
MAX_ID_LENGTH = 64
MAX_NAME_LENGTH = 128
MAX_SEQ = 2**63 - 1
MAX_SEED = 2**63 - 1
DEFAULT_MAX_BODY_BYTES = 64 * 1024 * 1024
