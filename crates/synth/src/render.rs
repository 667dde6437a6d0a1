//! Ray-cast renderer (parry3d): RGB with shading and shadows, depth and instance ids from the same rays.
