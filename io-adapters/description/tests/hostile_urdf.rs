//! Hostile URDF input (issue 17 item 13): deep nesting is refused with an
//! error naming the depth bound and the file, before the parser recurses.

use teleop_description::robot_description::{
    load_urdf_file, load_urdf_str, xml_too_deep, BuiltinRobot, DescriptionError, LoadOptions, MAX_XML_DEPTH,
};

fn deep(n: usize) -> String {
    let mut s = String::from("<?xml version=\"1.0\"?>\n<robot name=\"deep\">\n");
    for _ in 0..n {
        s.push_str("<a>");
    }
    for _ in 0..n {
        s.push_str("</a>");
    }
    s.push_str("\n</robot>\n");
    s
}

#[test]
fn a_urdf_nested_20000_deep_is_refused_naming_the_depth_and_the_file() {
    let dir = std::env::temp_dir().join(format!("hostile-urdf-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("deep.urdf");
    std::fs::write(&path, deep(20_000)).unwrap();
    let err = load_urdf_file(&path, &LoadOptions::kinematics("tip")).expect_err("refused");
    assert!(matches!(err, DescriptionError::TooDeep { limit: MAX_XML_DEPTH, line: 3, .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains("deep.urdf") && msg.contains(&format!("more than {MAX_XML_DEPTH} deep")), "{msg}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_built_in_robots_nest_5_deep_well_within_the_bound() {
    for r in [BuiltinRobot::parse("fr3").unwrap(), BuiltinRobot::parse("panda").unwrap()] {
        assert_eq!(xml_too_deep(r.urdf(), 5), None, "{}", r.name());
        assert!(xml_too_deep(r.urdf(), 4).is_some(), "{} nests 5 deep", r.name());
    }
    // Comments, CDATA and quoted '>' do not count as elements.
    let x = "<robot name=\"a>b\"><!-- <x><y><z> --><![CDATA[<q><r>]]><link name='l'/></robot>";
    assert_eq!(xml_too_deep(x, 2), None);
    assert_eq!(xml_too_deep(x, 1), Some(1));
    // At the bound it parses on to the URDF checks; one past it is refused.
    let err = load_urdf_str(&deep(MAX_XML_DEPTH - 1), "ok.urdf", &LoadOptions::kinematics("tip")).err().unwrap();
    assert!(!matches!(err, DescriptionError::TooDeep { .. }), "{err:?}");
    let err = load_urdf_str(&deep(MAX_XML_DEPTH), "x.urdf", &LoadOptions::kinematics("tip")).err().unwrap();
    assert!(matches!(err, DescriptionError::TooDeep { .. }), "{err:?}");
}
