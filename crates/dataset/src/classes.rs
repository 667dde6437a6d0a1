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
    /// The class's id under COCO's numbering (`generate --category-ids coco`), so that a
    /// COCO-trained DETR's class head (`train --class-head coco`) starts from its nearest COCO
    /// class: see [`coco_id_note`].
    pub coco_id: u64,
}

/// Why each class has the COCO id it has: COCO's own "bottle" (44) for bottles; COCO has no can or
/// box, so cans take "cup" (47), COCO's nearest upright cylinder, and boxes "book" (84), its
/// nearest small cuboid. Names in annotations.json stay ours (`can`, `box`).
pub fn coco_id_note() -> &'static str {
    "bottle = COCO 44 (bottle); can = COCO 47 (cup: COCO has no can); box = COCO 84 (book: COCO has no box)"
}

/// The generator's classes in id order: bottle 1 (base -> neck), can 2 and box 3 (either sign).
pub const BUILTIN_CLASSES: [ClassInfo; 3] = [
    ClassInfo {
        id: 1,
        name: "bottle",
        symmetry: Symmetry::None,
        coco_id: 44,
    },
    ClassInfo {
        id: 2,
        name: "can",
        symmetry: Symmetry::Flip,
        coco_id: 47,
    },
    ClassInfo {
        id: 3,
        name: "box",
        symmetry: Symmetry::Flip,
        coco_id: 84,
    },
];

/// Which numbering a generated dataset's category ids follow (`generate --category-ids`).
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum CategoryIds {
    /// Ours: bottle 1, can 2, box 3 (a model of 4 class indices).
    #[default]
    Own,
    /// COCO's ([`ClassInfo::coco_id`]): a model keeping DETR's 92-way head (91 indices) reads our
    /// classes where COCO has them, and our ids no longer collide with COCO's person (1) and
    /// bicycle (2).
    Coco,
}

impl CategoryIds {
    /// The id of `class` under this numbering.
    pub fn id(self, class: &ClassInfo) -> u64 {
        match self {
            Self::Own => class.id,
            Self::Coco => class.coco_id,
        }
    }

    /// Whether this is the default (for `skip_serializing_if`).
    pub fn is_own(&self) -> bool {
        *self == Self::Own
    }
}

/// Class indices of a model with COCO's class head (DETR's 91: ids 1..=90, index 91 no object).
pub const COCO_NUM_CLASSES: usize = 91;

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
        // COCO's numbering: bottle is COCO's bottle, and no id is COCO's person or bicycle.
        let coco: Vec<u64> = BUILTIN_CLASSES
            .iter()
            .map(|c| CategoryIds::Coco.id(c))
            .collect();
        assert_eq!(coco, [44, 47, 84]);
        assert!(
            coco.iter()
                .all(|&id| (3..COCO_NUM_CLASSES as u64).contains(&id))
        );
    }
}
