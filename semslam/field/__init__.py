"""Neural fields: hash-grid encoding, SDF network, colour and semantic heads."""

from semslam.field.field import FieldSpec, SemanticSDFField
from semslam.field.hashgrid import PRIMES, HashGridEncoding, HashGridSpec

__all__ = ["FieldSpec", "SemanticSDFField", "PRIMES", "HashGridEncoding", "HashGridSpec"]
