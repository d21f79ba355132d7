"""Rigid-body and cable geometry: SE(3) helpers, cable vectors, lengths and the Jacobian."""
