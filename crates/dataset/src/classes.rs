//! The class table: which category ids this project's data uses, their names and their direction
//! symmetry. A dataset carries its own table (`annotations.json`'s `categories`, read by
//! [`crate::coco`]) and a trained checkpoint carries its training set's (the `categories` of the model
//! config); [`BUILTIN_CLASSES`] is the generator's table, the fallback for a model that names none
//! (the shipped `lite` model, DETR checkpoints).

use crate::coco::{Category, Symmetry};

/// One class of the generator's table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClassInfo {
    /// COCO category id (= the model's class index).
    pub id: u64,
    /// Name as written in annotations.json.
    pub name: &'static str,
    /// Whether v and -v are the same direction.
    pub symmetry: Symmetry,
}

/// The generator's classes in id order: bottle 1 (base -> neck), can 2 and box 3 (either sign).
pub const BUILTIN_CLASSES: [ClassInfo; 3] = [
    ClassInfo {
        id: 1,
        name: "bottle",
        symmetry: Symmetry::None,
    },
    ClassInfo {
        id: 2,
        name: "can",
        symmetry: Symmetry::Flip,
    },
    ClassInfo {
        id: 3,
        name: "box",
        symmetry: Symmetry::Flip,
    },
];

/// The supercategory the generator writes.
pub const SUPERCATEGORY: &str = "object";

/// [`BUILTIN_CLASSES`] as dataset categories.
pub fn builtin_categories() -> Vec<Category> {
    BUILTIN_CLASSES
        .iter()
        .map(|class| Category {
            id: class.id,
            name: class.name.to_string(),
            supercategory: Some(SUPERCATEGORY.to_string()),
            symmetry: class.symmetry,
        })
        .collect()
}

/// The name of category `id` in `categories`, else `class N`.
pub fn class_name(categories: &[Category], id: u64) -> String {
    categories
        .iter()
        .find(|c| c.id == id)
        .map_or_else(|| format!("class {id}"), |c| c.name.clone())
}

/// Whether category `id` is flip-symmetric in `categories` (unknown ids have a sign).
pub fn is_flip_symmetric(categories: &[Category], id: u64) -> bool {
    categories
        .iter()
        .any(|c| c.id == id && c.symmetry == Symmetry::Flip)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_table_names_and_symmetries() {
        let categories = builtin_categories();
        assert_eq!(class_name(&categories, 1), "bottle");
        assert_eq!(class_name(&categories, 2), "can");
        assert_eq!(class_name(&categories, 3), "box");
        assert_eq!(class_name(&categories, 7), "class 7");
        assert!(!is_flip_symmetric(&categories, 1));
        assert!(is_flip_symmetric(&categories, 2) && is_flip_symmetric(&categories, 3));
        assert!(!is_flip_symmetric(&categories, 9));
    }
}
