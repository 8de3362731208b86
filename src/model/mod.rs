pub mod head_spec;
