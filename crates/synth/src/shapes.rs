//! Object geometry: parts of bottles, cans and boxes as parry3d shapes, shared by physics and renderer.
