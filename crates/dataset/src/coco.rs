//! The COCO+pose dataset reader with validation that names the bad annotation.
