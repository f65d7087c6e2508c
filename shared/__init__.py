"""The wire contract of the CLASP belief service (DESIGN §4): schemas, codecs, frames, errors and Zenoh keys.

Imports numpy and pydantic only, never torch, so clients and the simulated robot stay light:

- `shared.schemas`: pydantic models of every payload (validation included);
- `shared.codec`: the ``indices`` / ``packed`` / ``b64`` encodings;
- `shared.geometry`: frames and the depth -> (known_occupied, known_free) conversion;
- `shared.errors`: the error tree with stable codes;
- `shared.keys`: the Zenoh key expressions;
- `shared.limits`: every bound the contract enforces.
"""

from shared import codec, errors, geometry, keys, limits, schemas

__all__ = ["codec", "errors", "geometry", "keys", "limits", "schemas"]
