//! The COCO+pose annotations.json writer.
