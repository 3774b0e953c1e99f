pub mod pretrained;
