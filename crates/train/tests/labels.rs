//! The instruction prior on all 40 instructions of LIBERO's four standard suites (as the
//! official package defines them, `strata_data::libero_tasks`): each one's label and the
//! relation of the paper's list it falls under (the judgement calls are explained on
//! `strata_train::labels::PRIOR_LEXICON`).

use strata_train::labels::{default_lexicon, prior_match, Relation, WeakLabeler};

use Relation::*;

const EXPECTED: [(&str, Option<Relation>); 40] = [
    // libero_spatial
    (
        "pick up the black bowl between the plate and the ramekin and place it on the plate",
        Some(Between),
    ),
    (
        "pick up the black bowl next to the ramekin and place it on the plate",
        Some(RelativeDirection),
    ),
    (
        "pick up the black bowl from table center and place it on the plate",
        None,
    ),
    (
        "pick up the black bowl on the cookie box and place it on the plate",
        None,
    ),
    (
        "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
        Some(RelativeDirection),
    ),
    (
        "pick up the black bowl on the ramekin and place it on the plate",
        None,
    ),
    (
        "pick up the black bowl next to the cookie box and place it on the plate",
        Some(RelativeDirection),
    ),
    (
        "pick up the black bowl on the stove and place it on the plate",
        None,
    ),
    (
        "pick up the black bowl next to the plate and place it on the plate",
        Some(RelativeDirection),
    ),
    (
        "pick up the black bowl on the wooden cabinet and place it on the plate",
        None,
    ),
    // libero_object
    (
        "pick up the alphabet soup and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the cream cheese and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the salad dressing and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the bbq sauce and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the ketchup and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the tomato sauce and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the butter and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the milk and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the chocolate pudding and place it in the basket",
        Some(Containment),
    ),
    (
        "pick up the orange juice and place it in the basket",
        Some(Containment),
    ),
    // libero_goal
    (
        "open the middle drawer of the cabinet",
        Some(RelativeDirection),
    ),
    ("put the bowl on the stove", None),
    ("put the wine bottle on top of the cabinet", Some(Stacking)),
    (
        "open the top drawer and put the bowl inside",
        Some(RelativeDirection),
    ),
    ("put the bowl on top of the cabinet", Some(Stacking)),
    (
        "push the plate to the front of the stove",
        Some(DepthSelection),
    ),
    ("put the cream cheese in the bowl", Some(Containment)),
    ("turn on the stove", None),
    ("put the bowl on the plate", None),
    ("put the wine bottle on the rack", None),
    // libero_10 (LIBERO-Long)
    (
        "put both the alphabet soup and the tomato sauce in the basket",
        Some(Containment),
    ),
    (
        "put both the cream cheese box and the butter in the basket",
        Some(Containment),
    ),
    ("turn on the stove and put the moka pot on it", None),
    (
        "put the black bowl in the bottom drawer of the cabinet and close it",
        Some(RelativeDirection),
    ),
    (
        "put the white mug on the left plate and put the yellow and white mug on the right plate",
        Some(RelativeDirection),
    ),
    (
        "pick up the book and place it in the back compartment of the caddy",
        Some(Containment),
    ),
    (
        "put the white mug on the plate and put the chocolate pudding to the right of the plate",
        Some(RelativeDirection),
    ),
    (
        "put both the alphabet soup and the cream cheese box in the basket",
        Some(Containment),
    ),
    ("put both moka pots on the stove", None),
    (
        "put the yellow and white mug in the microwave and close it",
        Some(Containment),
    ),
];

#[test]
fn every_libero_instruction_has_its_label() {
    let official: Vec<&str> = [
        "libero_spatial",
        "libero_object",
        "libero_goal",
        "libero_10",
    ]
    .iter()
    .flat_map(|s| {
        strata_data::libero_tasks::suites()[*s]
            .iter()
            .map(String::as_str)
    })
    .collect();
    let listed: Vec<&str> = EXPECTED.iter().map(|(i, _)| *i).collect();
    assert_eq!(listed, official, "the list is LIBERO's, in benchmark order");
    let lexicon = default_lexicon();
    let labeler = WeakLabeler::new(None);
    let mut positive = 0;
    for (instruction, want) in EXPECTED {
        let got = prior_match(instruction, &lexicon).map(|e| e.relation);
        assert_eq!(got, want, "{instruction}");
        // Without gains the prior alone labels: positive → 1, otherwise unlabelled.
        let label = labeler.label(instruction);
        assert_eq!(label, want.map(|_| 1.0), "{instruction}");
        positive += want.is_some() as usize;
    }
    assert_eq!(positive, 29, "29 of 40 instructions name a relation");
}

#[test]
fn the_lexicon_is_configurable() {
    let only_between = vec![strata_train::labels::PriorPhrase {
        relation: Between,
        phrase: "between".into(),
    }];
    let l = WeakLabeler::new(None).with_lexicon(Some(only_between));
    assert_eq!(l.label("put the bowl between the plates"), Some(1.0));
    assert_eq!(l.label("place it in the basket"), None);
}
