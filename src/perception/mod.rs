//! Perception: what the agent sees (views rendered from Matterport3D skyboxes).

pub mod skybox;
