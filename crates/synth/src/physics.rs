//! The physics drop in rapier3d: objects fall into the bin and settle.
